//! `depthgen`: the command line of the depthgen toolchain. Thin by design: each subcommand in
//! `cmd/` parses its flags and calls a library crate.

mod cmd;

use clap::Parser;

/// mimalloc keeps freed pages for reuse: training allocates and frees multi-megabyte activations
/// every step, which glibc's allocator hands back to the kernel and faults in again.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    let cli = cmd::Cli::parse();
    match cmd::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // A closed stdout (`depthgen stats DIR | head -1`) ends quietly with the status a Unix
        // tool killed by SIGPIPE reports (128 + 13).
        Err(e) if cmd::StdoutClosed::is_broken_pipe(&e) => std::process::ExitCode::from(141),
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes joined by ": ", each cause once: many errors (io errors wrapped with
/// their path, candle's, serde's) already print their source, which `{:#}` would repeat.
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = String::new();
    let mut previous = String::new();
    for cause in e.chain() {
        let message = cause.to_string();
        if !previous.contains(&message) {
            if !text.is_empty() {
                text.push_str(": ");
            }
            text.push_str(&message);
        }
        previous = message;
    }
    text
}

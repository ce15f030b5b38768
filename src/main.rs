//! `depthgen`: the command line of the depthgen toolchain. Thin by design: each subcommand in
//! `cmd/` parses its flags and calls a library crate.

mod cmd;

use clap::Parser;

/// mimalloc keeps freed pages for reuse: training allocates and frees multi-megabyte activations
/// every step, which glibc's allocator hands back to the kernel and faults in again.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h (v3): milliseconds before freed memory is returned to
/// the kernel.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Freed memory stays mapped this long. At mimalloc's default (1 s) a training step's freed
/// activations went back to the kernel and were faulted in, zeroed, the next step: a fifth of the
/// depthwise decoder's step (`perf`: `clear_page_erms`). An idle process still returns its
/// memory after this delay.
const PURGE_DELAY_MS: std::ffi::c_long = 10_000;

/// Sets the purge delay unless the user set `MIMALLOC_PURGE_DELAY` (mimalloc reads it at start).
fn keep_freed_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    #[allow(unsafe_code)]
    // SAFETY: `mi_option_set` stores a value in mimalloc's option table, which it reads
    // atomically; it may be called from any thread at any time, and the option exists in the
    // linked mimalloc (v3, the `mimalloc` crate's default).
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS);
    }
}

/// Mesa's software renderer (llvmpipe, where there is no GPU; NVIDIA's EGL ignores this) draws
/// on the calling thread unless the user set `LP_NUM_THREADS`. Flights render on their own
/// threads already; llvmpipe's render threads beside them oversubscribe the cores and stretch
/// the NMPC's in-loop solve-time tail (two flights at once on two cores: p99 2.7-3.5 ms with
/// them, 0.8-1.2 ms in three runs of four without). Images are the same bytes either way.
fn render_on_the_calling_thread() {
    if std::env::var_os("LP_NUM_THREADS").is_some() {
        return;
    }
    #[allow(unsafe_code)]
    // SAFETY: called in `main` before any thread is started (argument parsing starts none), so
    // no other thread reads or writes the environment meanwhile.
    unsafe {
        std::env::set_var("LP_NUM_THREADS", "0");
    }
}

fn main() -> std::process::ExitCode {
    keep_freed_pages();
    let cli = cmd::Cli::parse();
    if cli.flies() {
        render_on_the_calling_thread();
    }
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

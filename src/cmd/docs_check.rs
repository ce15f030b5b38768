//! The docs are checked as a book build would check them: every `depthgen ...` command line in
//! the README and the guide (code blocks and inline spans) parses with this CLI, and every
//! relative link resolves to a file, and to a heading where it names one.

use std::path::{Path, PathBuf};

use clap::Parser as _;

/// The markdown files users read: the README, the guide, the dataset format, the protocol.
fn doc_files(root: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = ["README.md", "ARCHITECTURE.md", "datasets/README.md"]
        .iter()
        .chain(&["deploy/PROTOCOL.md"])
        .map(|f| root.join(f))
        .collect();
    let mut guide: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    guide.sort();
    files.extend(guide);
    files
}

/// The text outside code blocks, and the shell blocks' lines (```sh / ```bash; continuations
/// joined). Other blocks (diagrams, JSON) are neither prose nor commands.
fn split_code(text: &str) -> (String, Vec<String>) {
    let (mut prose, mut code, mut pending) = (String::new(), Vec::new(), String::new());
    let mut block: Option<bool> = None; // Some(is_shell) inside a block
    for line in text.lines() {
        if let Some(fence) = line.trim_start().strip_prefix("```") {
            block = match block {
                Some(_) => None,
                None => Some(["sh", "bash", "shell"].contains(&fence.trim())),
            };
            prose.push('\n');
            continue;
        }
        match block {
            None => {
                prose.push_str(line);
                prose.push('\n');
                continue;
            }
            Some(false) => continue,
            Some(true) => {}
        }
        let trimmed = line.trim();
        if let Some(head) = trimmed.strip_suffix('\\') {
            pending.push_str(head);
            pending.push(' ');
        } else {
            pending.push_str(trimmed);
            code.push(std::mem::take(&mut pending));
        }
    }
    (prose, code)
}

/// Inline code spans of the prose, line breaks inside them read as spaces.
fn inline_spans(prose: &str) -> Vec<String> {
    prose
        .split('`')
        .skip(1)
        .step_by(2)
        .map(|s| s.split_whitespace().collect::<Vec<_>>().join(" "))
        .collect()
}

/// The command line a doc line holds: from `depthgen` up to a comment, pipe, redirection or
/// the next command; `...` (elided arguments) left out; the usage notation read with every
/// optional `[part]` present and the first of `a|b` alternatives. A line with a `<placeholder>`
/// is not a command line.
fn command_words(line: &str) -> Option<Vec<String>> {
    let line = line
        .strip_prefix("./target/release/")
        .unwrap_or(line)
        .trim()
        .replace("\\|", "|");
    if !line.starts_with("depthgen ") && line != "depthgen" || line.contains('<') {
        return None;
    }
    let mut words = Vec::new();
    let (mut word, mut quote) = (String::new(), None::<char>);
    for c in line.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), c) => word.push(c),
            (None, '\'' | '"') => quote = Some(c),
            (None, c) if c.is_whitespace() => {
                if !word.is_empty() {
                    words.push(std::mem::take(&mut word));
                }
            }
            (None, c) => word.push(c),
        }
    }
    if !word.is_empty() {
        words.push(word);
    }
    let end = words
        .iter()
        .position(|w| ["#", "|", "&&", ">", ";", "&", "2>&1"].contains(&w.as_str()))
        .unwrap_or(words.len());
    words.truncate(end);
    let words = words
        .into_iter()
        .map(|w| w.replace(['[', ']'], ""))
        .filter(|w| !w.is_empty() && w != "...")
        .map(|w| match w.split_once('|') {
            Some((first, _)) if !w.contains(':') => first.to_string(),
            _ => w,
        })
        .collect();
    Some(words)
}

/// GitHub's anchor of a heading: lower case, spaces as '-', punctuation dropped.
fn anchor(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter_map(|c| match c {
            ' ' => Some('-'),
            c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
            _ => None,
        })
        .collect()
}

fn anchors(text: &str) -> Vec<String> {
    let (prose, _) = split_code(text);
    prose
        .lines()
        .filter_map(|l| l.strip_prefix('#'))
        .map(|h| anchor(h.trim_start_matches('#')))
        .collect()
}

/// `](target)` links of the prose that are not URLs, each checked: the file exists and holds
/// the heading a `#fragment` names.
fn broken_links(file: &Path, prose: &str) -> Vec<String> {
    let mut broken = Vec::new();
    for piece in prose.split("](").skip(1) {
        let Some(target) = piece.split(')').next() else {
            continue;
        };
        if target.contains("://") || target.starts_with("mailto:") || target.is_empty() {
            continue;
        }
        let (path, fragment) = target.split_once('#').unwrap_or((target, ""));
        let resolved = if path.is_empty() {
            file.to_path_buf()
        } else {
            file.parent().unwrap_or(Path::new(".")).join(path)
        };
        if !resolved.exists() {
            broken.push(format!("{}: {target}: no such file", file.display()));
        } else if !fragment.is_empty() {
            let text = std::fs::read_to_string(&resolved).unwrap_or_default();
            if !anchors(&text).iter().any(|a| a == fragment) {
                broken.push(format!("{}: {target}: no such heading", file.display()));
            }
        }
    }
    broken
}

#[test]
fn the_docs_commands_parse_and_links_resolve() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut problems = Vec::new();
    let mut checked = 0;
    for file in doc_files(root) {
        let text = std::fs::read_to_string(&file).expect("a doc file");
        let (prose, code) = split_code(&text);
        let spans = inline_spans(&prose);
        let lines = code.iter().map(|l| (l, true));
        for (line, whole) in lines.chain(spans.iter().map(|l| (l, false))) {
            let Some(words) = command_words(line) else {
                continue;
            };
            checked += 1;
            if let Err(e) = super::Cli::try_parse_from(&words) {
                use clap::error::ErrorKind;
                // An inline span may name a command or one of its flags without the rest of
                // its line; a code block's line must be whole.
                let fragment = matches!(
                    e.kind(),
                    ErrorKind::MissingRequiredArgument
                        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                        | ErrorKind::MissingSubcommand
                );
                let fine = matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion);
                if !fine && (whole || !fragment) {
                    let why = e.to_string().lines().next().unwrap_or_default().to_string();
                    problems.push(format!("{}: `{}`: {why}", file.display(), words.join(" ")));
                }
            }
        }
        problems.extend(broken_links(&file, &prose));
    }
    assert!(checked > 50, "only {checked} command lines found");
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

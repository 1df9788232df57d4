//! Docs that cannot rot: every `lcdrive …` command line in README.md, BENCHMARKS.md and
//! docs/*.md (fenced code blocks and inline code; `cargo run --release -- …` and
//! `target/release/lcdrive …` count too) must parse with the real command-line definition, every
//! `--config` it names must exist, and every relative link and image must resolve, anchors into
//! Markdown files included.
//!
//! A command in a code block must be complete (clap parses it without error). Inline code often
//! names a command and only the flags the sentence is about, so there a missing required argument
//! or subcommand is accepted; an unknown subcommand or flag, or a value clap refuses, is not.
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use clap::error::ErrorKind;
use clap::Parser;
use lcdrive::cli::Cli;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// README.md, BENCHMARKS.md (its commands say how each figure was made) and every Markdown file
/// directly in docs/.
fn doc_files() -> Vec<PathBuf> {
    let mut files = vec![root().join("README.md"), root().join("BENCHMARKS.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

/// One line of a Markdown file: its number (1-based), its text, and whether it is inside a fenced
/// code block.
struct Line<'a> {
    number: usize,
    text: &'a str,
    code: bool,
}

fn lines(md: &str) -> Vec<Line<'_>> {
    let mut fence: Option<&str> = None;
    let mut out = Vec::new();
    for (i, text) in md.lines().enumerate() {
        let t = text.trim_start();
        let marker = ["```", "~~~"].into_iter().find(|m| t.starts_with(m));
        match (fence, marker) {
            (None, Some(m)) => fence = Some(m),
            (Some(f), Some(m)) if f == m && t.trim_end() == m => fence = None,
            (Some(_), _) => out.push(Line { number: i + 1, text, code: true }),
            (None, None) => out.push(Line { number: i + 1, text, code: false }),
        }
    }
    out
}

/// The prose of a Markdown file as paragraphs (runs of non-blank lines outside code blocks, joined
/// with newlines, since inline code and link text may wrap), each with its first line's number.
fn paragraphs(md: &str) -> Vec<(usize, String)> {
    let mut out: Vec<(usize, String)> = Vec::new();
    let mut open = false;
    for l in lines(md) {
        if l.code || l.text.trim().is_empty() {
            open = false;
            continue;
        }
        match out.last_mut() {
            Some((_, p)) if open => {
                p.push('\n');
                p.push_str(l.text);
            }
            _ => out.push((l.number, l.text.to_string())),
        }
        open = true;
    }
    out
}

/// The contents of the inline code spans of a prose line (a run of n backticks up to the next run
/// of exactly n), and the line with those spans blanked out.
fn inline_code(text: &str) -> (Vec<String>, String) {
    let b = text.as_bytes();
    let (mut spans, mut rest) = (Vec::new(), String::new());
    let mut i = 0;
    while i < b.len() {
        if b[i] != b'`' {
            let next = text[i..].find('`').map_or(b.len(), |j| i + j);
            rest.push_str(&text[i..next]);
            i = next;
            continue;
        }
        let n = b[i..].iter().take_while(|&&c| c == b'`').count();
        let open_end = i + n;
        let mut j = open_end;
        let close = loop {
            match text[j..].find('`') {
                None => break None,
                Some(k) => {
                    let s = j + k;
                    let m = b[s..].iter().take_while(|&&c| c == b'`').count();
                    if m == n {
                        break Some(s);
                    }
                    j = s + m;
                }
            }
        };
        match close {
            Some(s) => {
                spans.push(text[open_end..s].replace('\n', " ").trim().to_string());
                rest.push(' ');
                i = s + n;
            }
            None => {
                rest.push_str(&text[i..]);
                break;
            }
        }
    }
    (spans, rest)
}

/// Split a command line into words the way a POSIX shell would for the simple commands the docs
/// show: single and double quotes, backslash escapes; it stops at a comment or at the first
/// operator (`|`, `;`, `&`, `&&`, `||`, `>`, `<`).
fn shell_words(line: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut word: Option<String> = None;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            ' ' | '\t' => {
                words.extend(word.take());
            }
            '#' if word.is_none() => break,
            '|' | ';' | '&' | '>' | '<' => break,
            '\'' => {
                let w = word.get_or_insert_with(String::new);
                for c in chars.by_ref() {
                    if c == '\'' {
                        break;
                    }
                    w.push(c);
                }
            }
            '"' => {
                let w = word.get_or_insert_with(String::new);
                while let Some(c) = chars.next() {
                    match c {
                        '"' => break,
                        '\\' => w.extend(chars.next()),
                        c => w.push(c),
                    }
                }
            }
            '\\' => word.get_or_insert_with(String::new).extend(chars.next()),
            c => word.get_or_insert_with(String::new).push(c),
        }
    }
    words.extend(word);
    words
}

/// The arguments, `lcdrive` first, if `line` runs lcdrive: `lcdrive …`, `…/lcdrive …` or
/// `cargo run [flags] -- …`, after any `VAR=value` environment words and a `$ ` prompt. A bare
/// `lcdrive` (the name, no arguments) is no command.
fn command(line: &str) -> Option<Vec<String>> {
    let line = line.trim();
    let line = line.strip_prefix("$ ").unwrap_or(line);
    let words = shell_words(line);
    let start = words.iter().position(|w| !is_env_assignment(w))?;
    let words = &words[start..];
    let args: Vec<String> = if words[0] == "lcdrive" || words[0].ends_with("/lcdrive") {
        words[1..].to_vec()
    } else if words.len() > 1 && words[0] == "cargo" && words[1] == "run" {
        let dashes = words.iter().position(|w| w == "--")?;
        words[dashes + 1..].to_vec()
    } else {
        return None;
    };
    if args.is_empty() {
        return None;
    }
    Some(std::iter::once("lcdrive".to_string()).chain(args).collect())
}

fn is_env_assignment(w: &str) -> bool {
    match w.split_once('=') {
        Some((name, _)) => {
            !name.is_empty() && name.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
        }
        None => false,
    }
}

/// A documented command and where it is.
struct Documented {
    place: String,
    inline: bool,
    args: Vec<String>,
}

/// Every command of one Markdown file: code-block lines (joined across trailing backslashes) and
/// inline code spans.
fn commands(file: &str, md: &str) -> Vec<Documented> {
    let mut out = Vec::new();
    let mut pending: Option<(usize, String)> = None;
    for l in lines(md).into_iter().filter(|l| l.code) {
        let (start, mut joined) = pending.take().unwrap_or((l.number, String::new()));
        let t = l.text.trim_end();
        if let Some(head) = t.strip_suffix('\\') {
            joined.push_str(head);
            joined.push(' ');
            pending = Some((start, joined));
            continue;
        }
        joined.push_str(t);
        if let Some(args) = command(&joined) {
            out.push(Documented { place: format!("{file}:{start}"), inline: false, args });
        }
    }
    for (line, text) in paragraphs(md) {
        // In a table cell `\|` is a literal `|`, inside code spans too (GitHub's tables).
        for span in inline_code(&text).0.iter().map(|s| s.replace("\\|", "|")) {
            if let Some(args) = command(&span) {
                out.push(Documented { place: format!("{file}:{line}"), inline: true, args });
            }
        }
    }
    out
}

/// Why a documented command is wrong, if it is.
fn check(cmd: &Documented) -> Result<(), String> {
    match Cli::try_parse_from(&cmd.args) {
        Ok(_) => {}
        Err(e) if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) => {}
        Err(e)
            if cmd.inline
                && matches!(
                    e.kind(),
                    ErrorKind::MissingRequiredArgument
                        | ErrorKind::MissingSubcommand
                        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                ) => {}
        Err(e) => return Err(e.render().to_string().trim_end().to_string()),
    }
    for (i, a) in cmd.args.iter().enumerate() {
        let config = match a.strip_prefix("--config=") {
            Some(v) => Some(v),
            None if a == "--config" || a == "-c" => cmd.args.get(i + 1).map(String::as_str),
            None => None,
        };
        if let Some(c) = config.filter(|c| c.starts_with("configs/")) {
            if !root().join(c).is_file() {
                return Err(format!("--config {c}: no such file in the repository"));
            }
        }
    }
    Ok(())
}

#[test]
fn documented_commands_parse() {
    let (mut n, mut errors) = (0, Vec::new());
    for path in doc_files() {
        let md = std::fs::read_to_string(&path).unwrap();
        let file = path.strip_prefix(root()).unwrap().display().to_string();
        for cmd in commands(&file, &md) {
            n += 1;
            if let Err(e) = check(&cmd) {
                errors.push(format!("{}: `{}`\n{e}", cmd.place, cmd.args.join(" ")));
            }
        }
    }
    assert!(
        errors.is_empty(),
        "{} of {n} documented commands do not parse:\n\n{}",
        errors.len(),
        errors.join("\n\n")
    );
    // The README alone documents more than this; fewer means the extraction broke.
    assert!(n >= 30, "only {n} documented commands found");
}

/// GitHub's anchor for each heading of a Markdown file: lower case, punctuation dropped, spaces
/// as hyphens, `-1`, `-2`, … for repeats.
fn anchors(md: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    for l in lines(md).into_iter().filter(|l| !l.code) {
        let Some(title) = l.text.strip_prefix('#').map(|t| t.trim_start_matches('#')) else { continue };
        if !title.starts_with(' ') {
            continue;
        }
        let base: String = title
            .trim()
            .trim_end_matches('#')
            .trim()
            .to_lowercase()
            .chars()
            .filter(|c| c.is_alphanumeric() || matches!(c, ' ' | '-' | '_'))
            .map(|c| if c == ' ' { '-' } else { c })
            .collect();
        let mut slug = base.clone();
        let mut k = 0;
        while seen.contains(&slug) {
            k += 1;
            slug = format!("{base}-{k}");
        }
        seen.insert(slug);
    }
    seen
}

/// The targets of the links and images of a paragraph (inline code removed): `[t](target)`,
/// `![a](target "title")` and reference definitions `[label]: target`.
fn link_targets(text: &str) -> Vec<String> {
    let (_, prose) = inline_code(text);
    let mut out = Vec::new();
    let mut rest = prose.as_str();
    while let Some(i) = rest.find("](") {
        let after = &rest[i + 2..];
        let end = after.find(')').unwrap_or(after.len());
        let target = after[..end].split_whitespace().next().unwrap_or("");
        out.push(target.trim_start_matches('<').trim_end_matches('>').to_string());
        rest = &after[end..];
    }
    for t in prose.lines().map(str::trim_start) {
        if let Some(close) = t.strip_prefix('[').and_then(|r| r.find("]:")) {
            if let Some(target) = t[close + 3..].split_whitespace().next() {
                out.push(target.to_string());
            }
        }
    }
    out
}

fn check_link(file: &Path, target: &str) -> Result<(), String> {
    if target.contains("://") || target.starts_with("mailto:") {
        return Ok(());
    }
    let (path, anchor) = target.split_once('#').unwrap_or((target, ""));
    let dest = if path.is_empty() { file.to_path_buf() } else { file.parent().unwrap().join(path) };
    if !dest.exists() {
        return Err(format!("{} does not exist", dest.strip_prefix(root()).unwrap_or(&dest).display()));
    }
    if !anchor.is_empty() && dest.extension().is_some_and(|x| x == "md") {
        let md = std::fs::read_to_string(&dest).unwrap();
        if !anchors(&md).contains(anchor) {
            return Err(format!("no heading with anchor #{anchor} in {}", dest.display()));
        }
    }
    Ok(())
}

#[test]
fn relative_links_resolve() {
    let (mut n, mut errors) = (0, Vec::new());
    for path in doc_files() {
        let md = std::fs::read_to_string(&path).unwrap();
        let file = path.strip_prefix(root()).unwrap().display().to_string();
        for (line, text) in paragraphs(&md) {
            for target in link_targets(&text) {
                n += 1;
                if let Err(e) = check_link(&path, &target) {
                    errors.push(format!("{file}:{line}: ({target}) {e}"));
                }
            }
        }
    }
    assert!(errors.is_empty(), "{} of {n} links do not resolve:\n{}", errors.len(), errors.join("\n"));
    assert!(n >= 20, "only {n} links found");
}

// The checks themselves: each must be able to fail.

fn doc(md: &str) -> Vec<Result<(), String>> {
    commands("t.md", md).iter().map(check).collect()
}

#[test]
fn a_misspelled_command_or_flag_is_refused() {
    let r = doc("```bash\nlcdrive evall --data d --planner gt --out o\n```\n");
    assert!(r.len() == 1 && r[0].as_ref().unwrap_err().contains("evall"), "{r:?}");
    let r = doc("```\ncargo run --release -- eval --data d --planner gt --outt o\n```\n");
    assert!(r.len() == 1 && r[0].as_ref().unwrap_err().contains("--outt"), "{r:?}");
    // A value clap refuses, inline too.
    let r = doc("Run `lcdrive train --stage 3 --data d --out o`.");
    assert!(r.len() == 1 && r[0].is_err(), "{r:?}");
    let r = doc("```\nlcdrive data synth --config configs/nope.toml --out d\n```\n");
    assert!(r.len() == 1 && r[0].as_ref().unwrap_err().contains("configs/nope.toml"), "{r:?}");
}

#[test]
fn a_code_block_command_must_be_complete_an_inline_one_need_not() {
    assert!(doc("```\nlcdrive eval --planner gt\n```\n")[0].is_err());
    assert_eq!(doc("`lcdrive eval --planner gt` and `lcdrive data`"), vec![Ok(()), Ok(())]);
    let ok = "```bash\n# a comment\nRAYON_NUM_THREADS=1 lcdrive data synth --config configs/tiny.toml \\\n    --set camera.frames=1 --out data/t   # why\n$ lcdrive eval --help\n```\n";
    assert_eq!(doc(ok), vec![Ok(()), Ok(())]);
}

#[test]
fn shell_words_and_inline_code_split_as_shell_and_markdown_do() {
    assert_eq!(
        shell_words(r#"lcdrive sim --set closed_loop.ego='"follow"' --out "a b" x\ y | head"#),
        ["lcdrive", "sim", "--set", "closed_loop.ego=\"follow\"", "--out", "a b", "x y"]
    );
    assert_eq!(shell_words("lcdrive data inspect d # comment"), ["lcdrive", "data", "inspect", "d"]);
    let (spans, rest) = inline_code("a `x` b ``y ` z`` c");
    assert_eq!(spans, ["x", "y ` z"]);
    assert_eq!(rest, "a   b   c");
    assert_eq!(command("cargo run --release --features cuda -- data inspect d").unwrap()[1], "data");
    assert_eq!(command("lcdrive"), None);
    assert_eq!(command("python3 scripts/x.py lcdrive"), None);
}

#[test]
fn inline_code_and_links_may_wrap_across_lines() {
    let r = doc("Run `lcdrive\nevall --help` first.\n\nThen `lcdrive eval\n--help`.");
    assert!(r.len() == 2 && r[0].as_ref().unwrap_err().contains("evall") && r[1].is_ok(), "{r:?}");
    let p = paragraphs("a [b\nc](d.md)\n\n```\n[x](y)\n```\ne");
    assert_eq!(p, [(1, "a [b\nc](d.md)".to_string()), (7, "e".to_string())]);
    assert_eq!(link_targets(&p[0].1), ["d.md"]);
}

#[test]
fn links_and_anchors_are_found_and_checked() {
    assert_eq!(
        link_targets("see [a](docs/x.md#y) and ![b](p.png \"t\") not `[c](d)`"),
        ["docs/x.md#y", "p.png"]
    );
    assert_eq!(link_targets("[label]: ../z.md"), ["../z.md"]);
    let a =
        anchors("# Stage 2 (GRPO)\n## The `Planner` trait\n```\n# not a heading\n```\n## Stage 2 (GRPO)\n");
    assert_eq!(
        a,
        BTreeSet::from(["stage-2-grpo".into(), "the-planner-trait".into(), "stage-2-grpo-1".into()])
    );
    let readme = root().join("README.md");
    assert!(check_link(&readme, "docs/no-such-page.md").is_err());
    assert!(check_link(&readme, "#no-such-heading").is_err());
    assert!(check_link(&readme, "https://example.com/x").is_ok());
}

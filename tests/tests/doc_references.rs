//! Every design reference in the repository points into its own `docs/`: each
//! `docs/<file>.md` cited in code, scripts or markdown exists, each `docs/<file>.md §N` (also
//! `§N.M`, `§§N–M`, `§N–§M`) names a section heading that exists in that file, and no source
//! file cites the old out-of-repo "DESIGN §" notes; every repository path the docs name in
//! backticks (`core/src/attention/sta.rs`, `docs/sta.md`, …) exists.

use std::path::{Path, PathBuf};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Source, script and documentation files under `dir` (build outputs and VCS data skipped).
fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if p.is_dir() {
            if !matches!(name.as_str(), "target" | ".git" | "node_modules" | "shared")
                && !name.starts_with('.')
            {
                files(&p, out);
            }
        } else if [".rs", ".py", ".md", ".sh", ".toml"]
            .iter()
            .any(|x| name.ends_with(x))
        {
            out.push(p);
        }
    }
}

/// Section numbers ("3", "2.3") that are headings of a markdown text (`## 3. …`, `### 2.3 …`).
fn headings(md: &str) -> Vec<String> {
    md.lines()
        .filter(|l| l.starts_with('#'))
        .filter_map(|l| {
            let num: String = l
                .trim_start_matches('#')
                .trim_start()
                .chars()
                .take_while(|c| c.is_ascii_digit() || *c == '.')
                .collect();
            let num = num.trim_end_matches('.').to_string();
            (!num.is_empty()).then_some(num)
        })
        .collect()
}

/// The section numbers cited right after one `docs/x.md` mention (`rest` starts after ".md"):
/// `§6`, `§2.3`, `§§2–3`, `§6–§7` (each end of a range is checked). `Err` for a `§` not
/// followed by a number.
fn cited_sections(rest: &str) -> Result<Vec<String>, String> {
    let s = rest.trim_start_matches([' ', '\u{a0}']);
    if !s.starts_with('§') {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    let mut s = s.trim_start_matches('§');
    loop {
        let num: String = s
            .chars()
            .take_while(|c| c.is_ascii_digit() || *c == '.')
            .collect();
        let num = num.trim_end_matches('.').to_string();
        // The docs' own `§N` placeholder ("cite as docs/x.md §N").
        if num.is_empty() && s.starts_with('N') && !s[1..].starts_with(char::is_alphanumeric) {
            return Ok(out);
        }
        if num.is_empty() {
            return Err(format!(
                "'§' not followed by a section number: {:?}",
                &s[..s.len().min(20)]
            ));
        }
        s = &s[num.len()..];
        out.push(num);
        // A range continues with '–' or '-' and an optional '§'.
        let t = s.trim_start_matches('.');
        match t.strip_prefix('–').or_else(|| t.strip_prefix('-')) {
            Some(next)
                if next
                    .trim_start_matches('§')
                    .starts_with(|c: char| c.is_ascii_digit()) =>
            {
                s = next.trim_start_matches('§');
            }
            _ => break,
        }
    }
    Ok(out)
}

#[test]
fn every_docs_reference_names_an_existing_file_and_section() {
    let root = repo_root();
    let mut all = Vec::new();
    files(&root, &mut all);
    assert!(
        all.len() > 50,
        "found only {} files under {}",
        all.len(),
        root.display()
    );
    let mut problems = Vec::new();
    let mut checked = 0;
    for path in &all {
        let Ok(text) = std::fs::read_to_string(path) else {
            continue;
        };
        let rel = path
            .strip_prefix(&root)
            .unwrap_or(path)
            .display()
            .to_string();
        if rel.ends_with("doc_references.rs") {
            continue; // this file's own examples
        }
        if path.extension().is_some_and(|e| e == "rs") && text.contains("DESIGN §") {
            problems.push(format!("{rel}: cites \"DESIGN §\" (not in the repository)"));
        }
        for (at, _) in text.match_indices("docs/") {
            let tail = &text[at + 5..];
            let name: String = tail
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-' || *c == '_')
                .collect();
            let Some(rest) = tail[name.len()..].strip_prefix(".md") else {
                continue;
            };
            let line = text[..at].lines().count().max(1);
            let doc = root.join("docs").join(format!("{name}.md"));
            let Ok(md) = std::fs::read_to_string(&doc) else {
                problems.push(format!("{rel}:{line}: docs/{name}.md does not exist"));
                continue;
            };
            match cited_sections(rest) {
                Err(e) => problems.push(format!("{rel}:{line}: docs/{name}.md {e}")),
                Ok(secs) => {
                    let have = headings(&md);
                    for s in secs {
                        checked += 1;
                        if !have.contains(&s) {
                            problems.push(format!("{rel}:{line}: docs/{name}.md has no §{s}"));
                        }
                    }
                }
            }
        }
    }
    assert!(
        checked > 20,
        "only {checked} section references found: is the scan broken?"
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

/// Backticked tokens of a markdown text that look like repository paths: a '/', a known
/// extension, no spaces or placeholders.
fn backticked_paths(md: &str) -> Vec<String> {
    md.split('`')
        .skip(1)
        .step_by(2)
        .filter(|t| {
            t.contains('/')
                && [".rs", ".py", ".md", ".sh", ".toml"]
                    .iter()
                    .any(|x| t.ends_with(x))
                && !t.contains([' ', '<', '>', '*', '{', '$'])
                && !t.starts_with('~')
                && !t.starts_with('/')
        })
        .map(str::to_string)
        .collect()
}

#[test]
fn every_path_the_docs_name_exists() {
    let root = repo_root();
    let mut docs = Vec::new();
    files(&root.join("docs"), &mut docs);
    docs.push(root.join("README.md"));
    let mut problems = Vec::new();
    let mut checked = 0;
    for doc in &docs {
        let Ok(md) = std::fs::read_to_string(doc) else {
            continue;
        };
        for path in backticked_paths(&md) {
            checked += 1;
            // From the repository root, next to the doc, or (short forms in a crate's
            // context, e.g. `ops/matmul.rs`) inside one crate.
            let mut bases = vec![root.clone(), doc.parent().unwrap_or(&root).to_path_buf()];
            for krate in [
                "core",
                "autograd",
                "models",
                "sim-bridge",
                "tools",
                "python",
            ] {
                bases.push(root.join(krate));
                bases.push(root.join(krate).join("src"));
            }
            if !bases.iter().any(|b| b.join(&path).exists()) {
                problems.push(format!("{}: `{path}` does not exist", doc.display()));
            }
        }
    }
    assert!(
        checked > 20,
        "only {checked} paths found: is the scan broken?"
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn section_citation_parser() {
    assert_eq!(
        backticked_paths("see `core/src/io/mod.rs` and `cargo test` or `a/<b>.rs`"),
        vec!["core/src/io/mod.rs"]
    );
    assert_eq!(cited_sections(" §6, see").unwrap(), vec!["6"]);
    assert_eq!(cited_sections(" §2.3.").unwrap(), vec!["2.3"]);
    assert_eq!(cited_sections(" §§2–3").unwrap(), vec!["2", "3"]);
    assert_eq!(cited_sections(" §6–§7").unwrap(), vec!["6", "7"]);
    assert!(cited_sections(" (read it)").unwrap().is_empty());
    assert!(cited_sections(" §workers").is_err());
    assert!(cited_sections(" §N`.").unwrap().is_empty());
    assert_eq!(
        headings("# T\n## 3. A\n### 2.3 B\ntext 4."),
        vec!["3", "2.3"]
    );
}

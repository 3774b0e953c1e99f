//! Every relative link of README.md and docs/*.md resolves: the file (or folder) exists, and a
//! `#anchor` names a heading of the target Markdown file by GitHub's slug rules (lower case,
//! punctuation dropped, spaces to hyphens, `-1`, `-2`, ... for repeated headings). Links with a
//! scheme (`https:`, `mailto:`) are not checked; links in code spans and fenced code blocks
//! are not links. Inline links and images (`[text](target)`, `![alt](target)`) and reference
//! definitions (`[label]: target`) are read. Pure Rust, no GPU.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// GitHub's heading slug of the heading text as written (inline code marks, emphasis and link
/// targets removed first, as the rendered text has none).
fn slug(heading: &str) -> String {
    let text = strip_inline(heading);
    let mut s = String::new();
    for c in text.trim().chars() {
        if c.is_alphanumeric() || c == '_' || c == '-' {
            s.extend(c.to_lowercase());
        } else if c == ' ' {
            s.push('-');
        }
    }
    s
}

/// The rendered text of inline Markdown: `[text](url)` -> text, backticks and `*` dropped.
fn strip_inline(s: &str) -> String {
    let mut out = String::new();
    let mut rest = s;
    while let Some(i) = rest.find('[') {
        out.push_str(&rest[..i]);
        let after = &rest[i + 1..];
        match after
            .find("](")
            .and_then(|j| after[j + 2..].find(')').map(|k| (j, j + 2 + k)))
        {
            Some((j, end)) => {
                out.push_str(&after[..j]);
                rest = &after[end + 1..];
            }
            None => {
                out.push('[');
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out.chars().filter(|&c| c != '`' && c != '*').collect()
}

/// The anchors of a Markdown file's ATX headings (outside fenced code), GitHub style.
fn anchors(text: &str) -> Vec<String> {
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = Vec::new();
    let mut fence: Option<String> = None;
    for line in text.lines() {
        let t = line.trim_start();
        if let Some(f) = fence_marker(t) {
            match &fence {
                Some(open) if f.starts_with(open.as_str()) => fence = None,
                Some(_) => {}
                None => fence = Some(f),
            }
            continue;
        }
        if fence.is_some() || line.starts_with("    ") {
            continue;
        }
        let hashes = t.chars().take_while(|&c| c == '#').count();
        if (1..=6).contains(&hashes) && t[hashes..].starts_with([' ', '\t']) {
            let title = t[hashes..].trim().trim_end_matches('#').trim_end();
            let base = slug(title);
            let n = seen.entry(base.clone()).or_insert(0);
            out.push(if *n == 0 {
                base.clone()
            } else {
                format!("{base}-{n}")
            });
            *n += 1;
        }
    }
    out
}

/// "```" or "~~~" (with its length) when the line opens or closes a fenced code block.
fn fence_marker(t: &str) -> Option<String> {
    for c in ['`', '~'] {
        let n = t.chars().take_while(|&x| x == c).count();
        if n >= 3 {
            return Some(std::iter::repeat_n(c, n).collect());
        }
    }
    None
}

/// A line with its code spans blanked out (so that links inside them are not read).
fn without_code_spans(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut in_code = false;
    for c in line.chars() {
        if c == '`' {
            in_code = !in_code;
            out.push(' ');
        } else {
            out.push(if in_code { ' ' } else { c });
        }
    }
    out
}

/// Every link target of a Markdown text with its 1-based line number.
fn links(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut fence: Option<String> = None;
    for (n, raw) in text.lines().enumerate() {
        let t = raw.trim_start();
        if let Some(f) = fence_marker(t) {
            match &fence {
                Some(open) if f.starts_with(open.as_str()) => fence = None,
                Some(_) => {}
                None => fence = Some(f),
            }
            continue;
        }
        if fence.is_some() {
            continue;
        }
        let line = without_code_spans(raw);
        // reference definitions: [label]: target
        let lt = line.trim_start();
        if lt.starts_with('[') && !lt.starts_with("[^") {
            if let Some(i) = lt.find("]:") {
                if let Some(target) = lt[i + 2..].split_whitespace().next() {
                    out.push((n + 1, target.to_string()));
                    continue;
                }
            }
        }
        // inline links and images: ](target) or ](target "title")
        let mut rest = line.as_str();
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = closing_paren(after) else {
                break;
            };
            let inner = after[..end].trim();
            let target = if let Some(stripped) = inner.strip_prefix('<') {
                stripped.split('>').next().unwrap_or("")
            } else {
                inner.split_whitespace().next().unwrap_or("")
            };
            out.push((n + 1, target.to_string()));
            rest = &after[end..];
        }
    }
    out
}

/// Index of the `)` that closes a link target (balanced parentheses inside it).
fn closing_paren(s: &str) -> Option<usize> {
    let mut depth = 0usize;
    for (i, c) in s.char_indices() {
        match c {
            '(' => depth += 1,
            ')' if depth == 0 => return Some(i),
            ')' => depth -= 1,
            _ => {}
        }
    }
    None
}

/// A target with a URL scheme (`https:`, `mailto:`, ...) is not a relative link.
fn has_scheme(target: &str) -> bool {
    match target.find(':') {
        Some(i) => {
            let scheme = &target[..i];
            !scheme.is_empty()
                && scheme
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "+.-".contains(c))
                && !target[..i].contains('/')
        }
        None => false,
    }
}

/// Percent-decoding of a link path (`%20` -> space).
fn decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok());
        if b[i] == b'%' {
            if let Some(v) = hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                out.push(v);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The broken links of `files` (Markdown paths under `root`), one message each.
fn broken_links(root: &Path, files: &[PathBuf]) -> Vec<String> {
    let mut problems = Vec::new();
    let mut heading_cache: HashMap<PathBuf, Vec<String>> = HashMap::new();
    for file in files {
        let text = std::fs::read_to_string(file)
            .unwrap_or_else(|e| panic!("cannot read {}: {e}", file.display()));
        let shown = file
            .strip_prefix(root)
            .unwrap_or(file)
            .display()
            .to_string();
        for (line, target) in links(&text) {
            if target.is_empty() {
                problems.push(format!("{shown}:{line}: empty link target"));
                continue;
            }
            if has_scheme(&target) {
                continue;
            }
            let (path_part, anchor) = match target.split_once('#') {
                Some((p, a)) => (p, Some(a)),
                None => (target.as_str(), None),
            };
            let path_part = path_part.split('?').next().unwrap_or("");
            let dest = if path_part.is_empty() {
                file.clone()
            } else if let Some(abs) = path_part.strip_prefix('/') {
                root.join(decode(abs))
            } else {
                file.parent().unwrap_or(root).join(decode(path_part))
            };
            if !dest.exists() {
                problems.push(format!(
                    "{shown}:{line}: `{target}`: {} does not exist",
                    dest.display()
                ));
                continue;
            }
            let Some(anchor) = anchor else { continue };
            if anchor.is_empty() {
                continue;
            }
            if dest.extension().and_then(|e| e.to_str()) != Some("md") {
                problems.push(format!(
                    "{shown}:{line}: `{target}`: an anchor into a file that is not Markdown"
                ));
                continue;
            }
            let key = dest.canonicalize().unwrap_or(dest.clone());
            let heads = heading_cache
                .entry(key)
                .or_insert_with(|| anchors(&std::fs::read_to_string(&dest).unwrap_or_default()));
            let want = decode(anchor).to_lowercase();
            if !heads.contains(&want) {
                problems.push(format!(
                    "{shown}:{line}: `{target}`: no heading with the anchor #{want} in {} (anchors: {})",
                    dest.display(),
                    heads.join(", ")
                ));
            }
        }
    }
    problems
}

/// README.md and every docs/*.md of the repository.
fn doc_files(root: &Path) -> Vec<PathBuf> {
    let mut files = vec![root.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .expect("docs/ exists")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

#[test]
fn every_relative_link_of_the_docs_resolves() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = doc_files(root);
    assert!(files.len() > 1, "no docs/*.md found");
    let n: usize = files
        .iter()
        .map(|f| links(&std::fs::read_to_string(f).unwrap()).len())
        .sum();
    assert!(n > 0, "no links found: the link reader is broken");
    let problems = broken_links(root, &files);
    assert!(
        problems.is_empty(),
        "{} broken link(s):\n{}",
        problems.len(),
        problems.join("\n")
    );
}

#[test]
fn slugs_follow_github() {
    assert_eq!(slug("The main job's last run"), "the-main-jobs-last-run");
    assert_eq!(
        slug("Set-up (Debian with a Rust toolchain, no GPU needed)"),
        "set-up-debian-with-a-rust-toolchain-no-gpu-needed"
    );
    assert_eq!(
        slug("Reading (`open_samples(path, &ReadOptions)`)"),
        "reading-open_samplespath-readoptions"
    );
    assert_eq!(slug("ntr gen-data"), "ntr-gen-data");
    assert_eq!(slug("A [link](x.md) in *it*"), "a-link-in-it");
    assert_eq!(
        anchors("# A\n## A\n```\n# not a heading\n```\n### A\n#no\n"),
        ["a", "a-1", "a-2"]
    );
}

#[test]
fn broken_links_are_found() {
    let dir = std::env::temp_dir().join(format!("ntr-docs-links-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("docs")).unwrap();
    std::fs::write(
        dir.join("docs/a.md"),
        "# Title\n\n## Some part\n\nSee [b](b.md#part-two), [self](#some-part), \
         [up](../README.md#top), ![pic](../pic.png) and [site](https://example.com/x).\n\n\
         [ref]: b.md#nowhere\n\n```\n[in code](missing.md)\n```\n\n`[span](missing.md)`\n",
    )
    .unwrap();
    std::fs::write(dir.join("docs/b.md"), "# B\n\n## Part two\n").unwrap();
    std::fs::write(
        dir.join("README.md"),
        "# Top\n\n[a](docs/a.md) [gone](docs/gone.md) [bad](docs/b.md#part-three)\n",
    )
    .unwrap();
    let files = doc_files(&dir);
    let problems = broken_links(&dir, &files);
    let _ = std::fs::remove_dir_all(&dir);
    let text = problems.join("\n");
    assert_eq!(problems.len(), 4, "{text}");
    assert!(text.contains("README.md:3: `docs/gone.md`"), "{text}");
    assert!(
        text.contains("README.md:3: `docs/b.md#part-three`"),
        "{text}"
    );
    assert!(text.contains("a.md:5: `../pic.png`"), "{text}");
    assert!(text.contains("a.md:7: `b.md#nowhere`"), "{text}");
}

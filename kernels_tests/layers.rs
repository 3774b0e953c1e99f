//! The layering of `src/` holds: a module names (`crate::x`) only modules of a lower layer,
//! and the files of one folder do not import each other in a circle. Read from the sources
//! (comments skipped), pure Rust, no GPU.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The library's top-level modules, lowest layer first; a module may use any module of a
/// lower line, none of its own line or above.
const LAYERS: &[&[&str]] = &[
    &["error", "rng", "geom", "progress"],
    &["device"],
    &["tensor"],
    &["checkpoint"],
    &["kernels"],
    &["autodiff"],
    &["nn"],
    &["data"],
    &["metrics"],
    &["world", "refine", "report"],
    &["model"],
    &["eval"],
    &["train"],
    &["diagnose", "plan", "selftest"],
    &["ablate"],
];

/// What a crate-root name other than a module stands for.
fn module_of(name: &str) -> &str {
    match name {
        "Error" | "Result" => "error",
        "Tensor" => "tensor",
        // `#[macro_export]` puts the kernel macro at the crate root
        "kernel" => "kernels",
        n => n,
    }
}

fn rank(module: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&module))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The source without comments (line comments; doc comments are line comments too).
fn code_of(path: &Path) -> String {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| match l.find("//") {
            // a `//` inside a string literal keeps the line; good enough for `use` paths
            Some(i) if !l[..i].contains('"') => &l[..i],
            _ => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn ident(s: &str) -> &str {
    let end = s
        .find(|c: char| !(c.is_alphanumeric() || c == '_'))
        .unwrap_or(s.len());
    &s[..end]
}

/// The first path segment after each `prefix::` in `code`: `prefix::a::b` gives `a`,
/// `prefix::{a, b::c}` gives `a` and `b`. `$crate::` (inside macros) is skipped.
fn heads_after(code: &str, prefix: &str) -> BTreeSet<String> {
    let pat = format!("{prefix}::");
    let mut out = BTreeSet::new();
    let mut from = 0;
    while let Some(i) = code[from..].find(&pat) {
        let at = from + i;
        from = at + pat.len();
        let before = code[..at].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$' || c == ':') {
            continue;
        }
        let rest = &code[from..];
        if let Some(list) = rest.strip_prefix('{') {
            // the items at brace depth 0, up to the matching `}`
            let (mut depth, mut item_start) = (0usize, true);
            for (j, c) in list.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => item_start = true,
                    c if item_start && !c.is_whitespace() => {
                        item_start = false;
                        let name = ident(&list[j..]);
                        if !name.is_empty() {
                            out.insert(name.to_string());
                        }
                    }
                    _ => {}
                }
            }
        } else if !ident(rest).is_empty() {
            out.insert(ident(rest).to_string());
        }
    }
    out
}

/// The library's top-level module a file of `src/` belongs to (`None` for lib.rs and the
/// binary's files).
fn top_module(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next()?.as_os_str().to_str()?.to_string();
    match first.as_str() {
        // the binary: main.rs and its command-line modules use the library as `ntr::`
        "lib.rs" | "main.rs" | "cli" => None,
        f => Some(f.trim_end_matches(".rs").to_string()),
    }
}

#[test]
fn modules_use_only_lower_layers() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = vec![];
    rust_files(&src, &mut files);
    let mut offences = vec![];
    let mut seen = BTreeSet::new();
    for f in &files {
        let Some(m) = top_module(&src, f) else {
            continue;
        };
        let Some(r) = rank(&m) else {
            offences.push(format!("{m}: not in LAYERS (add it where it belongs)"));
            continue;
        };
        seen.insert(m.clone());
        for used in heads_after(&code_of(f), "crate") {
            let u = module_of(&used);
            if u == m {
                continue;
            }
            match rank(u) {
                Some(ru) if ru < r => {}
                Some(_) => offences.push(format!(
                    "{}: uses crate::{used} ({u}), a layer at or above {m}",
                    f.strip_prefix(&src).unwrap().display()
                )),
                None => offences.push(format!(
                    "{}: uses crate::{used}, which is not a module in LAYERS",
                    f.strip_prefix(&src).unwrap().display()
                )),
            }
        }
    }
    offences.sort();
    offences.dedup();
    assert!(offences.is_empty(), "{}", offences.join("\n"));
    // the check read every layer (a renamed module would otherwise drop out unnoticed)
    for m in LAYERS.iter().flat_map(|l| l.iter()) {
        assert!(seen.contains(*m), "no source found for layer module {m}");
    }
}

/// A cycle in `graph`, if any, as the list of its nodes.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        g: &BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            match state.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let i = stack.iter().position(|s| s == m).unwrap();
                    return Some(stack[i..].to_vec());
                }
                0 => {
                    if let Some(c) = visit(m, g, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(n.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if state.get(n.as_str()).copied().unwrap_or(0) == 0 {
            let mut stack = vec![];
            if let Some(c) = visit(n, graph, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn files_of_a_folder_import_each_other_without_a_circle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = vec![];
    rust_files(&src, &mut files);
    let mut folders: BTreeMap<PathBuf, Vec<PathBuf>> = BTreeMap::new();
    for f in files {
        if f.file_name().is_some_and(|n| n != "mod.rs") {
            folders
                .entry(f.parent().unwrap().to_path_buf())
                .or_default()
                .push(f);
        }
    }
    let mut checked = 0;
    for (dir, files) in &folders {
        if dir == &src {
            continue; // the top level is the layering test's
        }
        let names: BTreeSet<String> = files
            .iter()
            .map(|f| f.file_stem().unwrap().to_str().unwrap().to_string())
            .collect();
        // `crate::world::x` names a sibling of src/world/ too
        let module_path = format!(
            "crate::{}",
            dir.strip_prefix(&src)
                .unwrap()
                .to_str()
                .unwrap()
                .replace('/', "::")
        );
        let mut graph = BTreeMap::new();
        for f in files {
            let me = f.file_stem().unwrap().to_str().unwrap().to_string();
            let code = code_of(f);
            let mut uses = heads_after(&code, "super");
            uses.extend(heads_after(&code, &module_path));
            let siblings: BTreeSet<String> = uses
                .into_iter()
                .filter(|u| names.contains(u) && *u != me)
                .collect();
            graph.insert(me, siblings);
        }
        checked += 1;
        if let Some(c) = find_cycle(&graph) {
            panic!(
                "{}: its files import each other in a circle: {} -> {}",
                dir.strip_prefix(&src).unwrap().display(),
                c.join(" -> "),
                c[0]
            );
        }
    }
    assert!(checked >= 10, "only {checked} folders read");
}

#[test]
fn the_checks_can_fail() {
    let code = "use crate::{data::Pose2, eval::x};\nuse super::{a, b::{c, d}, e};\n$crate::no";
    assert_eq!(
        heads_after(code, "crate"),
        ["data", "eval"].map(String::from).into()
    );
    assert_eq!(
        heads_after(code, "super"),
        ["a", "b", "e"].map(String::from).into()
    );
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    g.insert("b".to_string(), BTreeSet::from(["a".to_string()]));
    assert_eq!(find_cycle(&g).unwrap(), vec!["a", "b"]);
    g.insert("b".to_string(), BTreeSet::new());
    assert!(find_cycle(&g).is_none());
    assert!(rank("eval") < rank("train"));
}

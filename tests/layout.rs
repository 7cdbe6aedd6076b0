//! The layout keeps its promises (docs/development.md, "Layout"): the top-level modules of
//! `src/` import each other without a circle; the pure core (`geometry`, `control`) imports no
//! I/O module; the API never reaches into the MAVLink link; every module `lib.rs` declares is on
//! its map; and no function in `src/` is longer than 100 lines. Read from the source files
//! themselves (comments and test modules left out), so a change that breaks one fails here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const MAX_FN_LINES: usize = 100;

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(Result::ok)
        .map(|e| e.path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The file's code: `//` comments dropped, and everything from its `mod tests` on.
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = String::new();
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("mod tests") || t.starts_with("pub mod tests") {
            break;
        }
        if t.starts_with("//") {
            out.push('\n');
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    out
}

/// `src/a/b.rs` → `a`; `src/a.rs` → `a`.
fn top_module(path: &Path) -> String {
    let rel = path.strip_prefix(src()).expect("under src");
    let first = rel.components().next().expect("a component");
    first
        .as_os_str()
        .to_string_lossy()
        .trim_end_matches(".rs")
        .to_string()
}

/// Which top-level modules each top-level module names as `crate::…`.
fn imports() -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for f in files {
        let from = top_module(&f);
        if from == "main" || from == "lib" {
            continue;
        }
        let code = code(&f);
        let entry = edges.entry(from.clone()).or_default();
        for (i, _) in code.match_indices("crate::") {
            let rest = &code[i + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            // `crate::api_type!` is a macro, not a module.
            if !name.is_empty() && name != from && !rest[name.len()..].starts_with('!') {
                entry.insert(name);
            }
        }
    }
    edges
}

/// A path from `to` back to `from`, if there is one.
fn path_back(
    edges: &BTreeMap<String, BTreeSet<String>>,
    from: &str,
    to: &str,
) -> Option<Vec<String>> {
    let mut stack = vec![vec![to.to_string()]];
    let mut seen = BTreeSet::new();
    while let Some(path) = stack.pop() {
        let last = path.last().expect("non-empty").clone();
        if last == from {
            return Some(path);
        }
        if !seen.insert(last.clone()) {
            continue;
        }
        for next in edges.get(&last).into_iter().flatten() {
            let mut p = path.clone();
            p.push(next.clone());
            stack.push(p);
        }
    }
    None
}

#[test]
fn top_level_modules_import_each_other_without_a_circle() {
    let edges = imports();
    assert!(edges.len() > 10, "too few modules found: {edges:?}");
    let mut circles = Vec::new();
    for (from, tos) in &edges {
        for to in tos {
            if let Some(back) = path_back(&edges, from, to) {
                circles.push(format!("{from} → {}", back.join(" → ")));
            }
        }
    }
    assert!(circles.is_empty(), "import circles: {circles:#?}");
}

#[test]
fn the_core_is_pure_and_the_api_never_reaches_into_the_link() {
    let edges = imports();
    let pure = ["geometry", "control"];
    for m in pure {
        let bad: Vec<_> = edges[m]
            .iter()
            .filter(|t| !pure.contains(&t.as_str()))
            .collect();
        assert!(bad.is_empty(), "{m} (pure) imports {bad:?}");
    }
    assert!(
        !edges["api"].contains("link"),
        "the API imports the link: {:?}",
        edges["api"]
    );
}

#[test]
fn every_module_is_on_the_map_in_lib_rs() {
    let lib = std::fs::read_to_string(src().join("lib.rs")).expect("lib.rs");
    let declared: Vec<&str> = lib
        .lines()
        .filter_map(|l| l.strip_prefix("pub mod "))
        .map(|m| m.trim_end_matches(';'))
        .collect();
    assert!(declared.len() > 10, "{declared:?}");
    // Helpers without a room of their own are named on the map by the room that uses them.
    let helpers = ["openapi", "timing", "web"];
    for m in declared {
        if helpers.contains(&m) {
            assert!(lib.contains(&format!("`{m}`")) || lib.contains(m), "{m}");
            continue;
        }
        assert!(
            lib.contains(&format!("//! - [`{m}`]")),
            "lib.rs declares `{m}` but its map does not describe it"
        );
    }
}

/// Functions in `text` (its code lines) longer than `max` lines: (name, first line, lines).
fn long_functions(text: &str, max: usize) -> Vec<(String, usize, usize)> {
    let lines: Vec<&str> = text.lines().collect();
    let mut found = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let t = line.trim_start();
        let t = t
            .strip_prefix("pub(crate) ")
            .or_else(|| t.strip_prefix("pub(super) "))
            .or_else(|| t.strip_prefix("pub "))
            .unwrap_or(t);
        let t = t.strip_prefix("async ").unwrap_or(t);
        let t = t.strip_prefix("const ").unwrap_or(t);
        let Some(rest) = t.strip_prefix("fn ") else {
            continue;
        };
        let name: String = rest
            .chars()
            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
            .collect();
        // Count braces outside string and char literals until the body closes.
        let (mut depth, mut started, mut end) = (0i32, false, i);
        let mut in_str = false;
        'scan: for (j, l) in lines.iter().enumerate().skip(i) {
            let l = l.replace("'{'", "").replace("'}'", "").replace("'\"'", "");
            let mut prev = ' ';
            for c in l.chars() {
                match c {
                    '"' if prev != '\\' => in_str = !in_str,
                    '{' if !in_str => {
                        depth += 1;
                        started = true;
                    }
                    '}' if !in_str => depth -= 1,
                    ';' if !in_str && !started => {
                        end = j;
                        break 'scan; // a declaration without a body
                    }
                    _ => {}
                }
                prev = if prev == '\\' && c == '\\' { ' ' } else { c };
            }
            if started && depth <= 0 {
                end = j;
                break;
            }
        }
        let n = end - i + 1;
        if n > max {
            found.push((name, i + 1, n));
        }
    }
    found
}

#[test]
fn no_function_in_src_is_longer_than_100_lines() {
    // The measure itself: a function one line over the limit is found, one at it is not.
    let body = |n: usize| {
        let mut s = String::from("fn f() {\n");
        for _ in 0..n - 2 {
            s.push_str("    let s = \"}\";\n");
        }
        s.push_str("}\n");
        s
    };
    assert_eq!(
        long_functions(&body(MAX_FN_LINES + 1), MAX_FN_LINES).len(),
        1
    );
    assert!(long_functions(&body(MAX_FN_LINES), MAX_FN_LINES).is_empty());
    let mut files = Vec::new();
    rust_files(&src(), &mut files);
    let mut long = Vec::new();
    for f in files {
        for (name, line, n) in long_functions(&code(&f), MAX_FN_LINES) {
            long.push(format!("{}:{line} {name}: {n} lines", f.display()));
        }
    }
    assert!(
        long.is_empty(),
        "functions over {MAX_FN_LINES} lines (split them into named steps): {long:#?}"
    );
}

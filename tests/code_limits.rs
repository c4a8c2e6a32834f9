//! Rules of docs/ARCHITECTURE.md, enforced: no production function over 150 lines and no
//! production file over 1,500 lines, in the binary (`src/`) and every crate's `src/`; and no
//! database I/O in the stage crates (the controllers own it).
//!
//! Test code is exempt: `#[cfg(test)]` modules inside a file, and whole files that only tests
//! compile (`tests.rs`, `*_tests.rs`, `test_*.rs`). Lines are counted from a function's `fn` line
//! to its closing brace, comments and blank lines included, because that is what a reader scrolls.

use std::path::{Path, PathBuf};

const MAX_FUNCTION_LINES: usize = 150;
const MAX_FILE_LINES: usize = 1500;

/// One production Rust file's text with comments and the contents of string and char literals
/// blanked out (line structure kept), so that braces and `fn` can be found by plain scanning.
fn code_only(text: &str) -> String {
    let b = text.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    // Keeps newlines, blanks everything else.
    let blank = |c: u8| if c == b'\n' { b'\n' } else { b' ' };
    while i < b.len() {
        let c = b[i];
        let next = b.get(i + 1).copied();
        if c == b'/' && next == Some(b'/') {
            while i < b.len() && b[i] != b'\n' {
                out.push(b' ');
                i += 1;
            }
        } else if c == b'/' && next == Some(b'*') {
            // Block comments nest in Rust.
            let mut depth = 0usize;
            loop {
                if i >= b.len() {
                    break;
                }
                if b[i] == b'/' && b.get(i + 1) == Some(&b'*') {
                    depth += 1;
                    out.extend([b' ', b' ']);
                    i += 2;
                } else if b[i] == b'*' && b.get(i + 1) == Some(&b'/') {
                    depth -= 1;
                    out.extend([b' ', b' ']);
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    out.push(blank(b[i]));
                    i += 1;
                }
            }
        } else if c == b'r' && (next == Some(b'"') || next == Some(b'#')) && !ident_before(b, i) {
            // Raw string: r"..." or r#"..."# (any number of hashes).
            let mut j = i + 1;
            let mut hashes = 0;
            while j < b.len() && b[j] == b'#' {
                hashes += 1;
                j += 1;
            }
            if j < b.len() && b[j] == b'"' {
                let close: Vec<u8> = std::iter::once(b'"')
                    .chain(std::iter::repeat_n(b'#', hashes))
                    .collect();
                out.extend(std::iter::repeat_n(b' ', j + 1 - i));
                i = j + 1;
                while i < b.len() && !b[i..].starts_with(&close) {
                    out.push(blank(b[i]));
                    i += 1;
                }
                out.extend(std::iter::repeat_n(b' ', close.len().min(b.len() - i)));
                i += close.len();
            } else {
                out.push(c);
                i += 1;
            }
        } else if c == b'"' {
            out.push(b' ');
            i += 1;
            while i < b.len() && b[i] != b'"' {
                if b[i] == b'\\' {
                    out.push(b' ');
                    i += 1;
                }
                if i < b.len() {
                    out.push(blank(b[i]));
                    i += 1;
                }
            }
            out.push(b' ');
            i += 1;
        } else if c == b'\'' {
            // A char literal ('x', '\n', '\u{..}', '{') or a lifetime ('a): only the former is blanked.
            let rest = &b[i + 1..];
            let len = if rest.first() == Some(&b'\\') {
                rest.iter().skip(1).position(|&x| x == b'\'').map(|p| p + 2)
            } else if rest.len() >= 2 && rest[1] == b'\'' {
                Some(1)
            } else {
                None
            };
            match len {
                Some(n) => {
                    out.extend(std::iter::repeat_n(b' ', n + 2));
                    i += n + 2;
                }
                None => {
                    out.push(c);
                    i += 1;
                }
            }
        } else {
            out.push(c);
            i += 1;
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn ident_before(b: &[u8], i: usize) -> bool {
    i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_')
}

/// The name of the function whose signature starts on this (code-only) line, if any.
fn fn_name(line: &str) -> Option<&str> {
    let mut words = line.split_whitespace().peekable();
    while let Some(w) = words.next() {
        let qualifier = w.starts_with("pub")
            || matches!(w, "const" | "async" | "unsafe" | "extern" | "default")
            || w.starts_with('"');
        if w == "fn" {
            let name = words.next()?;
            let end = name
                .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                .unwrap_or(name.len());
            return (end > 0).then(|| &name[..end]);
        }
        if !qualifier {
            return None;
        }
    }
    None
}

struct Span {
    name: String,
    first_line: usize,
    lines: usize,
}

/// Production functions of one file (outside `#[cfg(test)]` modules) with their lengths.
fn functions(text: &str) -> Vec<Span> {
    let code = code_only(text);
    let raw: Vec<&str> = text.lines().collect();
    let mut spans = Vec::new();
    // (name, first line, brace depth outside it, body opened)
    let mut open: Vec<(String, usize, usize, bool)> = Vec::new();
    let mut depth = 0usize;
    let mut test_module_depth: Option<usize> = None;
    let mut cfg_test_pending = false;
    // Parentheses and brackets: a `;` inside them (`[u8; 4]`) does not end a declaration.
    let mut nesting = 0usize;
    for (index, line) in code.lines().enumerate() {
        let number = index + 1;
        let trimmed = raw.get(index).map(|l| l.trim()).unwrap_or("");
        if trimmed.starts_with("#[cfg(test)]") {
            cfg_test_pending = true;
        }
        let in_tests = test_module_depth.is_some();
        if !in_tests {
            if let Some(name) = fn_name(line) {
                open.push((name.to_string(), number, depth, false));
            }
        }
        let words: Vec<&str> = line.split_whitespace().collect();
        let declares_module = words.iter().any(|w| *w == "mod");
        if cfg_test_pending && declares_module && line.contains('{') && !in_tests {
            test_module_depth = Some(depth);
            cfg_test_pending = false;
        } else if cfg_test_pending && !trimmed.starts_with('#') && !trimmed.is_empty() {
            // `#[cfg(test)]` on something else (an item, `mod x;`): that item is not counted either.
            if let Some(last) = open.last() {
                if last.1 == number {
                    open.pop();
                }
            }
            cfg_test_pending = declares_module && !line.contains(';') && !line.contains('{');
        }
        for c in line.chars() {
            match c {
                '{' => {
                    if let Some(last) = open.last_mut() {
                        if !last.3 && depth == last.2 {
                            last.3 = true;
                        }
                    }
                    depth += 1;
                }
                '}' => {
                    depth = depth.saturating_sub(1);
                    if test_module_depth == Some(depth) {
                        test_module_depth = None;
                    }
                    while let Some(last) = open.last() {
                        if last.3 && last.2 == depth {
                            let (name, first_line, _, _) = open.pop().expect("checked");
                            spans.push(Span {
                                name,
                                first_line,
                                lines: number - first_line + 1,
                            });
                        } else {
                            break;
                        }
                    }
                }
                '(' | '[' => nesting += 1,
                ')' | ']' => nesting = nesting.saturating_sub(1),
                ';' if nesting == 0 => {
                    // A declaration without a body (trait method, extern fn).
                    if let Some(last) = open.last() {
                        if !last.3 && last.2 == depth {
                            open.pop();
                        }
                    }
                }
                _ => {}
            }
        }
    }
    spans
}

fn is_test_file(path: &Path) -> bool {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    name == "tests.rs" || name.ends_with("_tests.rs") || name.starts_with("test_")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") && !is_test_file(&path) {
            out.push(path);
        }
    }
}

fn production_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("src"), &mut files);
    let crates = std::fs::read_dir(root.join("crates")).expect("crates/ is readable");
    for krate in crates.flatten() {
        rust_files(&krate.path().join("src"), &mut files);
    }
    files.sort();
    files
}

/// The stage crates compute on in-memory data: none opens a database. sfm's synthetic-problem
/// generator (`tube.rs`, fixtures for tests and benchmarks) is the one declared exception.
const STAGE_CRATES: [&str; 5] = ["geometry", "estimators", "features", "matching", "sfm"];
const DATABASE_IO_EXCEPTIONS: [&str; 1] = ["crates/sfm/src/tube.rs"];

/// Uses of the database type or of SQLite in code (comments and strings already blanked):
/// `rusqlite`, or `Database` as a type (not an error variant's name, `Database(` / `Error::Database`).
fn database_uses(code: &str) -> Vec<usize> {
    let mut hits = Vec::new();
    for (n, line) in code.lines().enumerate() {
        let b = line.as_bytes();
        let mut found = line.contains("rusqlite");
        let mut from = 0;
        while let Some(k) = line[from..].find("Database") {
            let i = from + k;
            let end = i + "Database".len();
            let whole = !ident_before(b, i)
                && !b
                    .get(end)
                    .is_some_and(|c| c.is_ascii_alphanumeric() || *c == b'_');
            let variant = b.get(end) == Some(&b'(') || line[..i].ends_with("Error::");
            found |= whole && !variant;
            from = end;
        }
        if found {
            hits.push(n + 1);
        }
    }
    hits
}

#[test]
fn stage_crates_do_no_database_io() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut offenders = Vec::new();
    for krate in STAGE_CRATES {
        let manifest = std::fs::read_to_string(root.join("crates").join(krate).join("Cargo.toml"))
            .expect("stage crate manifest");
        if manifest.contains("rusqlite") {
            offenders.push(format!("crates/{krate}/Cargo.toml: depends on rusqlite"));
        }
        let mut files = Vec::new();
        rust_files(&root.join("crates").join(krate).join("src"), &mut files);
        for path in files {
            let shown = path
                .strip_prefix(root)
                .unwrap_or(&path)
                .display()
                .to_string();
            if DATABASE_IO_EXCEPTIONS.contains(&shown.as_str()) {
                continue;
            }
            let text = std::fs::read_to_string(&path).expect("source is UTF-8");
            for line in database_uses(&code_only(&text)) {
                offenders.push(format!("{shown}:{line}: uses the database"));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "database I/O in a stage crate (move it to endosfm-controllers):\n{}",
        offenders.join("\n")
    );
}

#[test]
fn the_database_scan_finds_types_not_variant_names() {
    assert_eq!(
        database_uses("let db = Database::open(p)?;\nfn f(d: &mut Database) {}"),
        [1, 2]
    );
    assert_eq!(database_uses("use rusqlite::Connection;"), [1]);
    assert!(database_uses(
        "Database(#[from] Error),\nMatchError::Database(e) => 1,\nMyDatabase, DatabaseStore"
    )
    .is_empty());
}

#[test]
fn no_production_function_is_over_150_lines_and_no_file_over_1500() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = production_files();
    assert!(
        files.len() > 100,
        "found only {} source files under {}",
        files.len(),
        root.display()
    );
    let mut offenders = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).expect("source is UTF-8");
        let shown = path
            .strip_prefix(root)
            .unwrap_or(path)
            .display()
            .to_string();
        let lines = text.lines().count();
        if lines > MAX_FILE_LINES {
            offenders.push(format!(
                "{shown}: {lines} lines (file limit {MAX_FILE_LINES})"
            ));
        }
        for span in functions(&text) {
            if span.lines > MAX_FUNCTION_LINES {
                offenders.push(format!(
                    "{shown}:{}: fn {} is {} lines (limit {MAX_FUNCTION_LINES})",
                    span.first_line, span.name, span.lines
                ));
            }
        }
    }
    assert!(
        offenders.is_empty(),
        "over the size limits:\n{}",
        offenders.join("\n")
    );
}

#[test]
fn the_scanner_measures_functions_and_skips_tests_strings_and_comments() {
    let source = r####"
pub fn outer(x: [u32; 2]) -> u32 {
    let s = "a } brace in a string { fn fake() {";
    let c = '}';
    let r = r#"raw } string"#;
    // a comment with fn commented() {
    /* block /* nested */ } */
    fn inner<'a>(y: &'a str) -> &'a str {
        y
    }
    x
}
trait T {
    fn declared(&self, a: [u8; 4]);
    fn defaulted(&self) {}
}
#[cfg(test)]
mod tests {
    fn not_counted() {
        let _ = 1;
    }
}
fn after() {}
"####;
    let spans = functions(source);
    let found: Vec<(&str, usize, usize)> = spans
        .iter()
        .map(|s| (s.name.as_str(), s.first_line, s.lines))
        .collect();
    assert_eq!(
        found,
        vec![
            ("inner", 8, 3),
            ("outer", 2, 11),
            ("defaulted", 15, 1),
            ("after", 23, 1)
        ],
    );
}

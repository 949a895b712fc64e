//! The architecture of `lib/`: a house with floors.
//!
//! Every file of `lib/` belongs to one layer, its first folder: `error` (0), `math` (1), `run` (2),
//! `io` (3), `deploy` (4), `commands` (5), `ui` (6). These tests read every `lib/**/*.rs` with a
//! small tokenizer (comments, strings and `#[cfg(test)]` items are skipped), collect the crate
//! paths the code names (`use crate::…`, `super::…`, `self::…`, relative `use child::…` and
//! `crate::…` paths in expressions and types), follow `pub use` re-exports to the module that
//! defines the item, and check two rules:
//!
//! - Rule A (layers): a module uses only modules of its own layer or of a lower one;
//! - Rule B (no cycles between siblings): inside every folder, the graph of its direct children
//!   (a deeper module counts as the child that contains it) has no cycle. Edges to the folder's
//!   own `mod.rs` or to an ancestor are not sibling edges and are ignored.
//!
//! A failure names each offending edge with the file and line that makes it. A third rule keeps
//! the functions short:
//!
//! - Rule C (short functions): no function of `lib/` outside tests spans more than
//!   [`MAX_FN_LINES`] lines from its `fn` to its closing brace; a longer one is split into named
//!   steps.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::Path;

/// The layers, lowest first; a module's rank is the index of its first path segment.
const LAYERS: [&str; 7] = ["error", "math", "run", "io", "deploy", "commands", "ui"];

/// Edges allowed to break Rule A, as `(from, to, why)` module paths; left out of Rule B too.
/// Empty: every import in lib/ points down. When an entry no longer occurs the test prints it,
/// so the list can only shrink; an edge not on the list fails.
const ALLOWED: &[(&str, &str, &str)] = &[];

/// Rule C's limit.
const MAX_FN_LINES: usize = 120;

// ------------------------------------------------------------------------------------------
// tokens

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Ident(String),
    /// `::`
    Path,
    Punct(char),
}

/// The tokens of one file with their line numbers; comments, string, byte-string, raw-string
/// and character literals are dropped (a lifetime is a `'` punctuation followed by its name).
fn tokenize(src: &str) -> Vec<(Tok, usize)> {
    let c: Vec<char> = src.chars().collect();
    let (mut i, mut line, mut out) = (0, 1, Vec::new());
    let count = |s: &[char]| s.iter().filter(|&&ch| ch == '\n').count();
    while i < c.len() {
        let ch = c[i];
        let next = c.get(i + 1).copied().unwrap_or('\0');
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && next == '/' {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && next == '*' {
            let (start, mut depth) = (i, 0);
            while i < c.len() {
                if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                    depth += 1;
                    i += 2;
                } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                    depth -= 1;
                    i += 2;
                    if depth == 0 {
                        break;
                    }
                } else {
                    i += 1;
                }
            }
            line += count(&c[start..i.min(c.len())]);
        } else if let Some(end) = raw_string_end(&c, i) {
            line += count(&c[i..end]);
            i = end;
        } else if ch == '"' || (ch == 'b' && next == '"') {
            let start = i;
            i += if ch == 'b' { 2 } else { 1 };
            while i < c.len() && c[i] != '"' {
                i += if c[i] == '\\' { 2 } else { 1 };
            }
            i += 1;
            line += count(&c[start..i.min(c.len())]);
        } else if ch == '\'' || (ch == 'b' && next == '\'') {
            let q = if ch == 'b' { i + 1 } else { i };
            if c.get(q + 1) == Some(&'\\') {
                // an escaped character literal: up to the closing quote
                i = q + 2;
                while i < c.len() && c[i] != '\'' {
                    i += 1;
                }
                i += 1;
            } else if c.get(q + 2) == Some(&'\'') {
                i = q + 3;
            } else {
                // a lifetime or a label
                out.push((Tok::Punct('\''), line));
                i = q + 1;
            }
        } else if ch.is_alphanumeric() || ch == '_' {
            if ch == 'r' && next == '#' && c.get(i + 2).is_some_and(|x| x.is_alphabetic() || *x == '_') {
                i += 2; // a raw identifier
            }
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            out.push((Tok::Ident(c[start..i].iter().collect()), line));
        } else if ch == ':' && next == ':' {
            out.push((Tok::Path, line));
            i += 2;
        } else {
            out.push((Tok::Punct(ch), line));
            i += 1;
        }
    }
    out
}

/// The end of a raw string (`r"…"`, `r#"…"#`, `br#"…"#`) starting at `i`, if one starts there.
fn raw_string_end(c: &[char], i: usize) -> Option<usize> {
    let mut j = i;
    if c.get(j) == Some(&'b') {
        j += 1;
    }
    if c.get(j) != Some(&'r') || (j > 0 && j == i && c[j - 1].is_alphanumeric()) {
        return None;
    }
    j += 1;
    let mut hashes = 0;
    while c.get(j) == Some(&'#') {
        hashes += 1;
        j += 1;
    }
    if c.get(j) != Some(&'"') {
        return None;
    }
    j += 1;
    while j < c.len() {
        if c[j] == '"' && (1..=hashes).all(|h| c.get(j + h) == Some(&'#')) {
            return Some(j + 1 + hashes);
        }
        j += 1;
    }
    Some(c.len())
}

fn is_ident(t: &Tok, s: &str) -> bool {
    matches!(t, Tok::Ident(x) if x == s)
}

// ------------------------------------------------------------------------------------------
// files, modules and the paths they name

/// One module's file, read: the paths it names (with line), its `pub use` re-exports
/// (name -> path) and glob re-exports, the items it defines, and its `#[cfg(test)] mod x;`.
#[derive(Debug, Default)]
struct Parsed {
    /// `(module the path is relative to, path segments, line)`; the module is the file's, or an
    /// inline module's inside it.
    paths: Vec<(Vec<String>, Vec<String>, usize)>,
    /// `pub use a::b::C as D;`: `D` -> (module, `a::b::C`).
    reexports: BTreeMap<String, (Vec<String>, Vec<String>)>,
    /// `pub use a::b::*;`.
    globs: Vec<(Vec<String>, Vec<String>)>,
    /// Names of the items defined here (fn, struct, enum, const, static, type, trait, mod, ...).
    items: BTreeSet<String>,
    /// Child modules declared `#[cfg(test)] mod x;` (their files are test code).
    test_mods: Vec<String>,
}

/// Whether the attribute tokens `#[ … ]` (from `[` to its `]`) are a `cfg` that needs `test`.
fn is_cfg_test(attr: &[(Tok, usize)]) -> bool {
    let names: Vec<&str> =
        attr.iter().filter_map(|(t, _)| if let Tok::Ident(s) = t { Some(s.as_str()) } else { None }).collect();
    names.first() == Some(&"cfg") && names.contains(&"test") && !names.contains(&"not") && !names.contains(&"any")
}

/// The index of the token closing the bracket opened at `open`.
fn matching(toks: &[(Tok, usize)], open: usize) -> usize {
    let mut depth = 0i32;
    for (k, (t, _)) in toks.iter().enumerate().skip(open) {
        match t {
            Tok::Punct('(' | '[' | '{') => depth += 1,
            Tok::Punct(')' | ']' | '}') => {
                depth -= 1;
                if depth == 0 {
                    return k;
                }
            }
            _ => {}
        }
    }
    toks.len() - 1
}

/// The end (exclusive) of the item, statement or field that starts at `i`: after its `;` or `,`
/// at depth 0, after the `{ … }` body it opens at depth 0 (unless `=` came first: `let x = S { .. };`),
/// or before the bracket that closes its container.
fn item_end(toks: &[(Tok, usize)], mut i: usize) -> usize {
    let mut assigned = false;
    let mut angle = 0i32;
    while i < toks.len() {
        match &toks[i].0 {
            Tok::Punct(';') => return i + 1,
            Tok::Punct(',') if angle == 0 => return i + 1,
            Tok::Punct('<') => angle += 1,
            Tok::Punct('>') if angle > 0 && !matches!(toks[i - 1].0, Tok::Punct('-' | '=')) => angle -= 1,
            Tok::Punct('=') => assigned = true,
            Tok::Punct('{') => {
                let close = matching(toks, i);
                if !assigned {
                    return close + 1;
                }
                i = close;
            }
            Tok::Punct('(' | '[') => i = matching(toks, i),
            Tok::Punct(')' | ']' | '}') => return i,
            _ => {}
        }
        i += 1;
    }
    i
}

/// Expands the use tree at `toks[i..]` (after `use`) into full paths, each with its line and
/// the name it binds (`None` for a glob). Returns the index after the closing `;`.
#[allow(clippy::type_complexity)]
fn use_tree(
    toks: &[(Tok, usize)],
    mut i: usize,
    prefix: &[String],
    out: &mut Vec<(Vec<String>, usize, Option<String>)>,
) -> usize {
    let mut path = prefix.to_vec();
    let mut line = toks.get(i).map_or(0, |t| t.1);
    while i < toks.len() {
        let (t, l) = &toks[i];
        match t {
            Tok::Ident(s) if s == "as" => {
                if let Some((Tok::Ident(alias), _)) = toks.get(i + 1) {
                    let p = if path.last().is_some_and(|x| x == "self") {
                        path[..path.len() - 1].to_vec()
                    } else {
                        path.clone()
                    };
                    out.push((p, line, Some(alias.clone())));
                    path.clear();
                }
                i += 2;
                continue;
            }
            Tok::Ident(s) => {
                if path.len() == prefix.len() {
                    line = *l;
                }
                path.push(s.clone());
            }
            Tok::Path => {}
            Tok::Punct('*') => {
                out.push((path.clone(), *l, None));
                path.clear();
            }
            Tok::Punct('{') => {
                let close = matching(toks, i);
                let mut k = i + 1;
                while k < close {
                    k = use_tree(toks, k, &path, out);
                }
                path.clear();
                i = close + 1;
                continue;
            }
            Tok::Punct(',' | ';' | '}') => {
                if path.len() > prefix.len() {
                    let (p, name) = if path.last().is_some_and(|x| x == "self") {
                        (path[..path.len() - 1].to_vec(), path[path.len() - 2].clone())
                    } else {
                        (path.clone(), path.last().unwrap().clone())
                    };
                    out.push((p, line, Some(name)));
                }
                return if matches!(t, Tok::Punct('}')) { i } else { i + 1 };
            }
            _ => {}
        }
        i += 1;
    }
    i
}

const ITEM_KEYWORDS: [&str; 10] =
    ["fn", "struct", "enum", "const", "static", "type", "trait", "mod", "union", "macro_rules"];

/// Reads one file of module `module`.
fn parse(module: &[String], src: &str) -> Parsed {
    let toks = tokenize(src);
    let mut p = Parsed::default();
    // inline modules: (path, brace depth at which they close)
    let mut stack: Vec<(Vec<String>, i32)> = vec![(module.to_vec(), -1)];
    let mut depth = 0i32;
    let mut i = 0;
    while i < toks.len() {
        let here = stack.last().unwrap().0.clone();
        let (t, line) = &toks[i];
        match t {
            Tok::Punct('#') => {
                // an attribute: #[…] or #![…]
                let open = if matches!(toks.get(i + 1), Some((Tok::Punct('!'), _))) { i + 2 } else { i + 1 };
                if matches!(toks.get(open), Some((Tok::Punct('['), _))) {
                    let close = matching(&toks, open);
                    if is_cfg_test(&toks[open + 1..close]) && open == i + 1 {
                        // skip the other attributes, then the item
                        let mut k = close + 1;
                        while matches!(toks.get(k), Some((Tok::Punct('#'), _))) {
                            k = matching(&toks, k + 1) + 1;
                        }
                        let end = item_end(&toks, k);
                        let decl: Vec<&Tok> = toks[k..end].iter().map(|(t, _)| t).collect();
                        if let Some(m) = decl.iter().position(|t| is_ident(t, "mod")) {
                            if let (Some(Tok::Ident(name)), Some(Tok::Punct(';'))) = (decl.get(m + 1), decl.get(m + 2))
                            {
                                p.test_mods.push(name.clone());
                            }
                        }
                        i = end;
                    } else {
                        i = close + 1;
                    }
                    continue;
                }
            }
            Tok::Punct('{') => depth += 1,
            Tok::Punct('}') => {
                depth -= 1;
                if stack.last().unwrap().1 == depth {
                    stack.pop();
                }
            }
            Tok::Ident(s) if s == "use" => {
                let public = i > 0 && (is_ident(&toks[i - 1].0, "pub") || matches!(toks[i - 1].0, Tok::Punct(')')));
                let mut paths = Vec::new();
                let end = use_tree(&toks, i + 1, &[], &mut paths);
                for (path, l, name) in paths {
                    if public {
                        match &name {
                            Some(n) => {
                                p.reexports.insert(n.clone(), (here.clone(), path.clone()));
                            }
                            None => p.globs.push((here.clone(), path.clone())),
                        }
                    }
                    p.paths.push((here.clone(), path, l));
                }
                i = end;
                continue;
            }
            Tok::Ident(s) if s == "mod" => {
                if let (Some((Tok::Ident(name), _)), Some((Tok::Punct('{'), _))) = (toks.get(i + 1), toks.get(i + 2)) {
                    let mut m = here.clone();
                    m.push(name.clone());
                    p.items.insert(name.clone());
                    stack.push((m, depth));
                    depth += 1;
                    i += 3;
                    continue;
                }
                if let Some((Tok::Ident(name), _)) = toks.get(i + 1) {
                    p.items.insert(name.clone());
                }
            }
            Tok::Ident(s) if ITEM_KEYWORDS.contains(&s.as_str()) && !(i > 0 && toks[i - 1].0 == Tok::Punct('\'')) => {
                let k = if s == "macro_rules" { i + 2 } else { i + 1 };
                if let Some((Tok::Ident(name), _)) = toks.get(k) {
                    if stack.len() == 1 && depth == 0 {
                        p.items.insert(name.clone());
                    }
                }
            }
            Tok::Ident(s)
                if (s == "crate" || s == "super" || s == "self")
                    && toks.get(i + 1).is_some_and(|t| t.0 == Tok::Path) =>
            {
                if i > 0 && matches!(toks[i - 1].0, Tok::Punct('$') | Tok::Path) {
                    i += 1;
                    continue;
                }
                let mut path = vec![s.clone()];
                let mut k = i + 1;
                while toks.get(k).is_some_and(|t| t.0 == Tok::Path) {
                    match toks.get(k + 1) {
                        Some((Tok::Ident(x), _)) => path.push(x.clone()),
                        _ => break,
                    }
                    k += 2;
                }
                p.paths.push((here.clone(), path, *line));
                i = k;
                continue;
            }
            _ => {}
        }
        i += 1;
    }
    p
}

/// The module path of a file under `lib/` (`math/gain/mod.rs` -> `math::gain`; `lib.rs` -> root).
fn module_of(rel: &str) -> Vec<String> {
    let rel = rel.strip_suffix(".rs").unwrap_or(rel);
    let mut segs: Vec<String> = rel.split('/').map(String::from).collect();
    if segs.last().is_some_and(|s| s == "mod" || s == "lib") {
        segs.pop();
    }
    segs
}

fn show(m: &[String]) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

/// One use of a module by another, and where.
#[derive(Debug, Clone)]
struct Edge {
    from: Vec<String>,
    to: Vec<String>,
    file: String,
    line: usize,
}

impl Edge {
    fn describe(&self) -> String {
        format!("{}:{}: {} -> {}", self.file, self.line, show(&self.from), show(&self.to))
    }
}

/// The crate's modules and every edge between them, from `(path under lib/, source)` pairs.
struct Graph {
    edges: Vec<Edge>,
    /// Paths that start `crate::x` with `x` not a layer (an old flat path or a shim).
    stray: Vec<String>,
}

/// Resolves a path named in a module to an absolute one (`None`: an external crate).
type Absolute<'a> = dyn Fn(&[String], &[String]) -> Option<Vec<String>> + 'a;

fn build(files: &[(String, String)]) -> Graph {
    let parsed: BTreeMap<Vec<String>, (String, Parsed)> =
        files.iter().map(|(rel, src)| (module_of(rel), (format!("lib/{rel}"), parse(&module_of(rel), src)))).collect();
    // modules whose files are test code, and everything under them
    let test_roots: Vec<Vec<String>> = parsed
        .iter()
        .flat_map(|(m, (_, p))| {
            p.test_mods.iter().map(move |t| {
                let mut x = m.clone();
                x.push(t.clone());
                x
            })
        })
        .collect();
    let parsed: BTreeMap<_, _> =
        parsed.into_iter().filter(|(m, _)| !test_roots.iter().any(|t| m.starts_with(t))).collect();
    let modules: BTreeSet<Vec<String>> = parsed.keys().cloned().collect();

    // absolute path of `path` named in module `base`, or None for an external crate
    let absolute = |base: &[String], path: &[String]| -> Option<Vec<String>> {
        let mut cur = base.to_vec();
        let mut rest = path;
        match rest.first().map(String::as_str) {
            Some("crate") => {
                cur.clear();
                rest = &rest[1..];
            }
            Some("self") => rest = &rest[1..],
            Some("super") => {
                while rest.first().is_some_and(|s| s == "super") {
                    cur.pop();
                    rest = &rest[1..];
                }
            }
            Some(first) => {
                let mut child = cur.clone();
                child.push(first.to_string());
                if !modules.contains(&child) {
                    return None;
                }
            }
            None => return None,
        }
        cur.extend(rest.iter().cloned());
        Some(cur)
    };
    // the module that defines the item at absolute path `abs`, following re-exports
    fn target(
        abs: &[String],
        modules: &BTreeSet<Vec<String>>,
        parsed: &BTreeMap<Vec<String>, (String, Parsed)>,
        absolute: &Absolute<'_>,
        fuel: usize,
    ) -> Vec<String> {
        let mut k = abs.len();
        while k > 0 && !modules.contains(&abs[..k]) {
            k -= 1;
        }
        let m = abs[..k].to_vec();
        let (Some(item), Some((_, p)), true) = (abs.get(k), parsed.get(&m), fuel > 0) else { return m };
        if p.items.contains(item) {
            return m;
        }
        if let Some((base, path)) = p.reexports.get(item) {
            if let Some(mut a) = absolute(base, path) {
                a.extend(abs[k + 1..].iter().cloned());
                return target(&a, modules, parsed, absolute, fuel - 1);
            }
            return m;
        }
        for (base, path) in &p.globs {
            if let Some(mut a) = absolute(base, path) {
                if modules.contains(&a)
                    && parsed.get(&a).is_some_and(|(_, q)| q.items.contains(item) || q.reexports.contains_key(item))
                {
                    a.extend(abs[k..].iter().cloned());
                    return target(&a, modules, parsed, absolute, fuel - 1);
                }
            }
        }
        m
    }

    let mut edges = Vec::new();
    let mut stray = Vec::new();
    for (m, (file, p)) in &parsed {
        for (base, path, line) in &p.paths {
            let Some(abs) = absolute(base, path) else { continue };
            if path.first().is_some_and(|s| s == "crate") && abs.first().is_some_and(|s| !LAYERS.contains(&s.as_str()))
            {
                stray.push(format!("{file}:{line}: crate::{} is not under a layer", abs.join("::")));
                continue;
            }
            let to = target(&abs, &modules, &parsed, &absolute, 8);
            if &to != m {
                edges.push(Edge { from: m.clone(), to, file: file.clone(), line: *line });
            }
        }
    }
    Graph { edges, stray }
}

fn rank(m: &[String]) -> Option<usize> {
    LAYERS.iter().position(|l| m.first().is_some_and(|f| f == l))
}

fn allowed(e: &Edge) -> bool {
    ALLOWED.iter().any(|(f, t, _)| show(&e.from) == *f && show(&e.to) == *t)
}

/// Rule A: the edges that point to a higher layer, except the allowed ones.
fn upward(g: &Graph) -> Vec<String> {
    let mut bad: Vec<String> = g.stray.clone();
    for e in &g.edges {
        if let (Some(a), Some(b)) = (rank(&e.from), rank(&e.to)) {
            if b > a && !allowed(e) {
                bad.push(format!("{} (layer {} uses layer {})", e.describe(), LAYERS[a], LAYERS[b]));
            }
        }
    }
    bad
}

/// Rule B: every cycle among the children of a folder, as its edges with file:line.
fn cycles(g: &Graph) -> Vec<String> {
    // (folder, child) -> (child -> first edge)
    let mut by_folder: BTreeMap<Vec<String>, BTreeMap<String, BTreeMap<String, &Edge>>> = BTreeMap::new();
    for e in g.edges.iter().filter(|e| !allowed(e)) {
        let common = e.from.iter().zip(&e.to).take_while(|(a, b)| a == b).count();
        if common < e.from.len() && common < e.to.len() {
            let folder = e.from[..common].to_vec();
            by_folder
                .entry(folder)
                .or_default()
                .entry(e.from[common].clone())
                .or_default()
                .entry(e.to[common].clone())
                .or_insert(e);
        }
    }
    let mut found = Vec::new();
    for (folder, adj) in &by_folder {
        let mut reported: BTreeSet<BTreeSet<String>> = BTreeSet::new();
        for start in adj.keys() {
            // shortest path from start's successors back to start
            let mut prev: BTreeMap<String, String> = BTreeMap::new();
            let mut queue: VecDeque<String> = VecDeque::from([start.clone()]);
            let mut closed = None;
            while let Some(u) = queue.pop_front() {
                for v in adj.get(&u).map(|x| x.keys().cloned().collect::<Vec<_>>()).unwrap_or_default() {
                    if &v == start {
                        closed = Some(u.clone());
                        queue.clear();
                        break;
                    }
                    if !prev.contains_key(&v) {
                        prev.insert(v.clone(), u.clone());
                        queue.push_back(v);
                    }
                }
            }
            let Some(last) = closed else { continue };
            let mut nodes = vec![last.clone()];
            while let Some(p) = prev.get(nodes.last().unwrap()) {
                nodes.push(p.clone());
                if p == start {
                    break;
                }
            }
            if nodes.last() != Some(start) {
                nodes.push(start.clone());
            }
            nodes.reverse(); // start .. last
            let set: BTreeSet<String> = nodes.iter().cloned().collect();
            if !reported.insert(set) {
                continue;
            }
            let mut text = format!("cycle among the children of {}:", show(folder));
            for (k, u) in nodes.iter().enumerate() {
                let v = &nodes[(k + 1) % nodes.len()];
                text.push_str(&format!("\n    {}", adj[u][v].describe()));
            }
            found.push(text);
        }
    }
    found
}

fn lib_files() -> Vec<(String, String)> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<(String, String)>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, root, out);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/");
                out.push((rel, std::fs::read_to_string(&p).unwrap()));
            }
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("lib");
    let mut out = Vec::new();
    walk(&root, &root, &mut out);
    out
}

/// The functions of one file, outside `#[cfg(test)]` items, that span more than
/// [`MAX_FN_LINES`] lines: (name, line of `fn`, lines).
fn long_functions(src: &str) -> Vec<(String, usize, usize)> {
    let toks = tokenize(src);
    let mut out = Vec::new();
    let mut i = 0;
    while i < toks.len() {
        match &toks[i].0 {
            Tok::Punct('#') if matches!(toks.get(i + 1), Some((Tok::Punct('['), _))) => {
                let close = matching(&toks, i + 1);
                if is_cfg_test(&toks[i + 2..close]) {
                    let mut k = close + 1;
                    while matches!(toks.get(k), Some((Tok::Punct('#'), _))) {
                        k = matching(&toks, k + 1) + 1;
                    }
                    i = item_end(&toks, k);
                } else {
                    i = close + 1;
                }
                continue;
            }
            Tok::Ident(f) if f == "fn" => {
                if let Some((Tok::Ident(name), line)) = toks.get(i + 1) {
                    let body = (i + 2..toks.len()).find(|&k| matches!(toks[k].0, Tok::Punct('{' | ';')));
                    if let Some(open) = body.filter(|&k| toks[k].0 == Tok::Punct('{')) {
                        let len = toks[matching(&toks, open)].1 - line + 1;
                        if len > MAX_FN_LINES {
                            out.push((name.clone(), *line, len));
                        }
                    }
                }
            }
            _ => {}
        }
        i += 1;
    }
    out
}

fn files(list: &[(&str, &str)]) -> Vec<(String, String)> {
    list.iter().map(|(p, s)| (p.to_string(), s.to_string())).collect()
}

/// Rule A on `lib/`: every module uses only its own layer or lower ones (error < math < run < io
/// < deploy < commands < ui), apart from the commented allow-list; prints the allow-list entries
/// that no longer occur.
#[test]
fn imports_point_down_the_layers() {
    let g = build(&lib_files());
    assert!(g.edges.len() > 300, "the checker found only {} edges in lib/", g.edges.len());
    let bad = upward(&g);
    for (f, t, why) in ALLOWED {
        if !g.edges.iter().any(|e| show(&e.from) == *f && show(&e.to) == *t) {
            println!("allow-list entry no longer occurs, remove it: {f} -> {t} ({why})");
        }
    }
    assert!(bad.is_empty(), "imports that point up the layers:\n  {}", bad.join("\n  "));
}

/// Rule B on `lib/`: no cycle among the children of any folder (the layers at the crate root,
/// the modules of each layer, the modules of each folder inside them).
#[test]
fn no_cycles_between_siblings() {
    let g = build(&lib_files());
    let c = cycles(&g);
    assert!(c.is_empty(), "{}", c.join("\n"));
}

/// The checker is not vacuous: on small synthetic crates it finds an upward edge (with its
/// file:line, also through `super::` and a `pub use` re-export) and a cycle between siblings,
/// and it does not count paths in comments, strings or `#[cfg(test)]` code.
#[test]
fn the_checker_finds_upward_edges_and_cycles() {
    let up = files(&[
        ("lib.rs", "pub mod math;\npub mod run;\n"),
        ("math/mod.rs", "pub mod a;\npub mod b;\n"),
        ("math/a.rs", "//! doc\nuse std::fmt;\n\nuse crate::run::x::Y;\n"),
        ("math/b.rs", "pub fn f() -> u8 { super::super::run::Z }\n"),
        ("run/mod.rs", "pub mod x;\npub use x::Z;\n"),
        ("run/x.rs", "pub struct Y;\npub const Z: u8 = 1;\n"),
    ]);
    let g = build(&up);
    let bad = upward(&g);
    assert_eq!(bad.len(), 2, "{bad:?}");
    assert!(bad[0].starts_with("lib/math/a.rs:4: math::a -> run::x"), "{bad:?}");
    assert!(bad[1].starts_with("lib/math/b.rs:1: math::b -> run::x"), "{bad:?}");
    assert!(cycles(&g).is_empty());

    let cyc = files(&[
        ("lib.rs", "pub mod math;\n"),
        ("math/mod.rs", "pub mod p;\npub mod q;\npub mod r;\n"),
        ("math/p.rs", "use super::q::Q;\npub struct P;\n"),
        ("math/q.rs", "pub struct Q(crate::math::r::R);\n"),
        ("math/r.rs", "pub struct R;\nfn g() { let _ = crate::math::p::P; }\n"),
    ]);
    let g = build(&cyc);
    assert!(upward(&g).is_empty());
    let c = cycles(&g);
    assert_eq!(c.len(), 1, "{c:?}");
    for e in [
        "lib/math/p.rs:1: math::p -> math::q",
        "lib/math/q.rs:1: math::q -> math::r",
        "lib/math/r.rs:2: math::r -> math::p",
    ] {
        assert!(c[0].contains(e), "{e} not in {}", c[0]);
    }

    let quiet = files(&[
        ("lib.rs", "pub mod math;\npub mod ui;\n"),
        ("math/mod.rs", "pub mod a;\n#[cfg(test)]\nmod tests;\n"),
        (
            "math/a.rs",
            "// use crate::ui::x;\n/* crate::ui::x /* nested */ */\nconst S: &str = \"crate::ui::x\";\n\
             const R: &str = r#\"crate::ui::x \"quoted\"\"#;\nfn f<'a>(c: char) -> bool { c == '\"' }\n\
             #[cfg(test)]\nmod tests {\n    use crate::ui::x;\n}\n#[cfg(test)]\nuse crate::ui::x;\n",
        ),
        ("math/tests.rs", "use crate::ui::x;\n"),
        ("ui/mod.rs", "pub mod x;\n"),
        ("ui/x.rs", "use crate::math::a;\n"),
    ]);
    let g = build(&quiet);
    assert!(upward(&g).is_empty(), "{:?}", upward(&g));
    assert_eq!(g.edges.len(), 1, "{:?}", g.edges);
}

/// Rule C on `lib/`: no function outside tests (the `#[cfg(test)]` items and the test module
/// files they declare) spans more than [`MAX_FN_LINES`] lines; names each that does.
#[test]
fn no_function_is_longer_than_the_limit() {
    let lib = lib_files();
    let test_files: Vec<&String> = lib.iter().map(|(p, _)| p).filter(|p| p.ends_with("/tests.rs")).collect();
    let long: Vec<String> = lib
        .iter()
        .filter(|(p, _)| !test_files.contains(&p))
        .flat_map(|(p, src)| {
            long_functions(src).into_iter().map(move |(f, l, n)| format!("lib/{p}:{l}: {f}, {n} lines"))
        })
        .collect();
    assert!(long.is_empty(), "functions over {MAX_FN_LINES} lines (split them into named steps):\n{}", long.join("\n"));
}

/// Rule C's reader measures a function from `fn` to its closing brace, counts nested ones on
/// their own, and leaves out `#[cfg(test)]` items and bodiless declarations.
#[test]
fn the_function_length_reader_measures_bodies_and_skips_tests() {
    let body = |n: usize| (0..n).map(|k| format!("    let _x{k} = {k};\n")).collect::<String>();
    let src = format!(
        "fn short() {{\n{}}}\n\nfn long() {{\n{}}}\ntrait T {{ fn decl(&self); }}\n#[cfg(test)]\nmod tests {{\n    fn in_test() {{\n{}    }}\n}}\n",
        body(3),
        body(MAX_FN_LINES - 1),
        body(MAX_FN_LINES + 10)
    );
    assert_eq!(long_functions(&src), vec![("long".to_string(), 7, MAX_FN_LINES + 1)]);
}

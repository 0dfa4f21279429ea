//! The house's layering: every module of `src/` stands above what it uses, so the imports between its files form
//! no circle. A file's uses are its `crate::`, `super::`, `self::` paths and the paths through its own child modules
//! (`use child::x`, `child::f()`), resolved to the deepest module file they name. Two things are not uses: a
//! parent's `pub use child::X` (a facade re-exporting its children) and code under `#[cfg(test)]` (tests may reach
//! across layers).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use regex::Regex;

type Module = Vec<String>;

/// Every module of `src/` by its path (`model::ops` for src/model/ops.rs, `model` for src/model/mod.rs), with the
/// file that holds it.
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    fn walk(dir: &Path, prefix: &[String], out: &mut BTreeMap<Module, PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_stem().unwrap().to_string_lossy().to_string();
            let mut module = prefix.to_vec();
            if path.is_dir() {
                module.push(name);
                walk(&path, &module, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                if !matches!(name.as_str(), "mod" | "lib" | "main") {
                    module.push(name);
                }
                out.insert(module, path);
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(src, &[], &mut out);
    out
}

/// The deepest module that a path (from the crate root) lies in.
fn resolve<'a>(modules: &'a BTreeMap<Module, PathBuf>, path: &[String]) -> Option<&'a Module> {
    (0..=path.len()).rev().find_map(|k| modules.get_key_value(&path[..k]).map(|(m, _)| m))
}

/// The code of a file that counts: without comments and without its `#[cfg(test)]` part.
fn counted_code(text: &str) -> String {
    let code: Vec<&str> = text.lines().map(|l| l.split("//").next().unwrap()).collect();
    let code = code.join("\n");
    code.split("#[cfg(test)]").next().unwrap().to_string()
}

/// The modules `module` (whose file holds `text`) uses.
fn uses(modules: &BTreeMap<Module, PathBuf>, module: &Module, text: &str) -> BTreeSet<Module> {
    let code = counted_code(text);
    let is_child = |name: &str| modules.contains_key(&[module.as_slice(), &[name.to_string()]].concat());
    let facade = Regex::new(r"pub use (\w+)::[^;]*;").unwrap();
    let code = facade.replace_all(&code, |c: &regex::Captures| if is_child(&c[1]) { String::new() } else { c[0].to_string() });
    let prefixed = Regex::new(r"\b(crate|super|self)((?:::\w+)+)(?:::\{([^;]*?)\})?").unwrap();
    let through_child = Regex::new(r"(?:^|[^:\w])(\w+)((?:::\w+)+)(?:::\{([^;]*?)\})?").unwrap();
    let mut paths: Vec<Module> = Vec::new();
    let mut push = |base: Module, rest: &str, group: Option<&str>| {
        let full: Module = base.into_iter().chain(rest.split("::").filter(|s| !s.is_empty()).map(String::from)).collect();
        for item in group.into_iter().flat_map(|g| g.split(',')) {
            let first = item.trim().trim_matches(|c| c == '{' || c == '}').split("::").next().unwrap().trim();
            if !first.is_empty() && first != "self" {
                paths.push([full.clone(), vec![first.to_string()]].concat());
            }
        }
        paths.push(full);
    };
    for c in prefixed.captures_iter(&code) {
        let mut rest: Vec<&str> = c[2].split("::").filter(|s| !s.is_empty()).collect();
        let base: Module = match &c[1] {
            "crate" => vec![],
            "self" => module.clone(),
            _ => {
                // `super` from a.rs or a/mod.rs alike is a's parent; each further `super` one more level up
                let mut base = module[..module.len().saturating_sub(1)].to_vec();
                while rest.first() == Some(&"super") {
                    rest.remove(0);
                    base.pop();
                }
                base
            }
        };
        push(base, &rest.join("::"), c.get(3).map(|g| g.as_str()));
    }
    for c in through_child.captures_iter(&code) {
        if is_child(&c[1]) {
            push(module.iter().cloned().chain([c[1].to_string()]).collect(), &c[2], c.get(3).map(|g| g.as_str()));
        }
    }
    paths.iter().filter_map(|p| resolve(modules, p)).filter(|m| *m != module).cloned().collect()
}

/// The strongly connected components of more than one module (Tarjan).
fn circles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    struct Search<'a> {
        graph: &'a BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<&'a Module, (usize, usize)>,
        stack: Vec<&'a Module>,
        found: Vec<Vec<Module>>,
    }
    impl<'a> Search<'a> {
        fn visit(&mut self, v: &'a Module) -> usize {
            let n = self.index.len();
            self.index.insert(v, (n, n));
            self.stack.push(v);
            let mut low = n;
            for w in &self.graph[v] {
                match self.index.get(w) {
                    None => low = low.min(self.visit(w)),
                    Some(&(wi, _)) if self.stack.contains(&w) => low = low.min(wi),
                    Some(_) => {}
                }
            }
            self.index.insert(v, (n, low));
            if low == n {
                let at = self.stack.iter().position(|m| *m == v).unwrap();
                let component: Vec<Module> = self.stack.drain(at..).cloned().collect();
                if component.len() > 1 {
                    self.found.push(component);
                }
            }
            low
        }
    }
    let mut search = Search { graph, index: BTreeMap::new(), stack: Vec::new(), found: Vec::new() };
    for v in graph.keys() {
        if !search.index.contains_key(v) {
            search.visit(v);
        }
    }
    search.found
}

fn name(m: &Module) -> String {
    if m.is_empty() {
        "crate".into()
    } else {
        m.join("::")
    }
}

fn graph_of(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let modules = modules(src);
    modules.iter().map(|(m, file)| (m.clone(), uses(&modules, m, &std::fs::read_to_string(file).unwrap()))).collect()
}

#[test]
fn the_modules_of_src_form_no_import_circle() {
    let graph = graph_of(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    assert!(graph.len() > 50, "only {} modules found under src/", graph.len());
    let found = circles(&graph);
    let described: Vec<String> = found
        .iter()
        .map(|c| {
            let edges: Vec<String> =
                c.iter().flat_map(|a| graph[a].iter().filter(|b| c.contains(b)).map(move |b| format!("{} -> {}", name(a), name(b)))).collect();
            edges.join(", ")
        })
        .collect();
    assert!(found.is_empty(), "import circles: {}", described.join("; "));
}

/// The checker itself finds a circle, through each kind of path it reads, and ignores what it should.
#[test]
fn the_checker_sees_a_circle_through_every_kind_of_path() {
    let dir = std::env::temp_dir().join(format!("nodrift3r-layers-{}", std::process::id()));
    let files = [
        ("lib.rs", "pub mod a;\npub mod b;\npub mod c;\n"),
        // a -> b through a `crate::` group
        ("a/mod.rs", "mod inner;\npub use inner::Thing;\nuse crate::b::{Helper};\n"),
        // a's facade re-export of its child is no use; the child's `super::` is
        ("a/inner.rs", "use super::super::c::Deep;\npub struct Thing;\n"),
        // b -> a only in tests: not counted
        ("b.rs", "pub struct Helper;\n#[cfg(test)]\nmod tests { use crate::a::Thing; }\n"),
        // a path in a comment is no use
        ("c.rs", "pub struct Deep;\n// crate::a::Thing in a comment is no use\n"),
    ];
    let write = |files: &[(&str, &str)]| {
        let _ = std::fs::remove_dir_all(&dir);
        for (f, text) in files {
            let p = dir.join(f);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(p, text).unwrap();
        }
    };
    write(&files);
    let g = graph_of(&dir);
    let m = |s: &str| s.split("::").map(String::from).collect::<Module>();
    assert_eq!(g[&m("a")], BTreeSet::from([m("b")]));
    assert_eq!(g[&m("a::inner")], BTreeSet::from([m("c")]));
    assert!(g[&m("b")].is_empty() && g[&m("c")].is_empty());
    assert!(circles(&g).is_empty());

    // c uses a's child by a plain path: a::inner -> c -> a::inner
    let mut looped = files.to_vec();
    looped[4] = ("c.rs", "pub struct Deep;\nfn f() -> crate::a::inner::Thing { todo!() }\n");
    write(&looped);
    let found = circles(&graph_of(&dir));
    assert_eq!(found.len(), 1);
    assert_eq!(found[0].iter().cloned().collect::<BTreeSet<_>>(), BTreeSet::from([m("a::inner"), m("c")]));
    let _ = std::fs::remove_dir_all(&dir);
}

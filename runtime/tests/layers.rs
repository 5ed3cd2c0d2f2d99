//! The house plan, checked: the runtime's modules import only from their own layer or a lower one
//! (the layers are listed in `src/lib.rs`), same-layer imports form no cycle, the device core
//! imports nothing from a host crate, and the core's whole dependency tree (from Cargo.lock) holds
//! no host dependency.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The runtime's top-level modules, bottom up (`src/lib.rs`). The CLI (`main.rs`, `cli/`) is layer 5.
const LAYERS: &[(&str, u8)] = &[
    ("limits", 1),
    ("atomic", 1),
    ("heap", 1),
    ("process", 1),
    ("data", 2),
    ("view", 3),
    ("model_folder", 3),
    ("gallery_file", 3),
    ("engine", 3),
    ("source", 3),
    ("open_set", 4),
    ("recognizer", 4),
    ("trace", 4),
];

/// Crates that only a host may use: the device core must not reach any of them, even indirectly.
const HOST_CRATES: &[&str] = &[
    "tract-onnx",
    "tract-core",
    "image",
    "clap",
    "candle-core",
    "candle-nn",
    "safetensors",
    "serde_json",
    "memmap2",
    "libc",
    "anyhow",
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The code lines of a file: comments (doc comments included) left out.
fn code_lines(text: &str) -> impl Iterator<Item = &str> {
    text.lines().filter(|l| !l.trim_start().starts_with("//"))
}

/// The top-level module a file of `src/` belongs to (`None` for `lib.rs`), and the CLI's files as
/// `"cli"`.
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let rel = file.strip_prefix(src).unwrap();
    let first = rel.components().next().unwrap().as_os_str().to_str().unwrap();
    match first {
        "lib.rs" => None,
        "main.rs" | "cli" => Some("cli".into()),
        other => Some(other.trim_end_matches(".rs").to_string()),
    }
}

/// The top-level modules of this crate that `text` names, as `crate::X` (inside the library) or
/// `metaview_runtime::X` (the CLI).
fn imports(text: &str, prefix: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    for line in code_lines(text) {
        let mut rest = line;
        while let Some(at) = rest.find(prefix) {
            let after = &rest[at + prefix.len()..];
            let name: String = after.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if !name.is_empty() && name.chars().next().unwrap().is_lowercase() {
                found.insert(name);
            }
            rest = after;
        }
    }
    found
}

fn layer(module: &str) -> u8 {
    if module == "cli" {
        return 5;
    }
    LAYERS
        .iter()
        .find(|(name, _)| *name == module)
        .unwrap_or_else(|| panic!("module `{module}` has no layer: add it to LAYERS and to the list in src/lib.rs"))
        .1
}

#[test]
fn no_module_imports_from_a_higher_layer_and_no_cycles() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut upward = Vec::new();
    for file in &files {
        let Some(module) = module_of(&src, file) else { continue };
        let text = std::fs::read_to_string(file).unwrap();
        let prefix = if module == "cli" { "metaview_runtime::" } else { "crate::" };
        for target in imports(&text, prefix) {
            if target == module {
                continue;
            }
            if layer(&target) > layer(&module) {
                upward.push(format!(
                    "{} ({module}, layer {}) imports {target} (layer {})",
                    file.display(),
                    layer(&module),
                    layer(&target)
                ));
            }
            graph.entry(module.clone()).or_default().insert(target);
        }
    }
    assert!(upward.is_empty(), "upward imports:\n{}", upward.join("\n"));
    // Every module in LAYERS exists, so that the table cannot go stale.
    for (name, _) in LAYERS {
        assert!(
            src.join(format!("{name}.rs")).is_file() || src.join(name).is_dir(),
            "LAYERS names `{name}`, which is gone"
        );
    }
    // No cycles (depth-first search with colours).
    fn visit<'a>(
        n: &'a str,
        g: &'a BTreeMap<String, BTreeSet<String>>,
        state: &mut BTreeMap<&'a str, u8>,
        path: &mut Vec<&'a str>,
    ) {
        match state.get(n) {
            Some(2) => return,
            Some(1) => panic!("import cycle: {} -> {n}", path.join(" -> ")),
            _ => {}
        }
        state.insert(n, 1);
        path.push(n);
        for m in g.get(n).into_iter().flatten() {
            visit(m, g, state, path);
        }
        path.pop();
        state.insert(n, 2);
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        visit(n, &graph, &mut state, &mut Vec::new());
    }
}

#[test]
fn the_core_names_no_host_crate() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("core/src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    assert!(files.len() >= 8, "the core's sources are in runtime/core/src");
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        for line in code_lines(&text) {
            for host in [
                "metaview_runtime",
                "metaview_trainer",
                "metaview_firmware_sim",
                "extern crate alloc",
                "extern crate std",
            ] {
                assert!(!line.contains(host), "{}: `{}` names the host ({host})", file.display(), line.trim());
            }
        }
    }
}

#[test]
fn the_cores_dependency_tree_holds_no_host_crate() {
    let lock = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.lock")).unwrap();
    // name -> direct dependency names, from the lock file's [[package]] tables.
    let mut deps: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for table in lock.split("[[package]]").skip(1) {
        let name = table.lines().find_map(|l| l.strip_prefix("name = \"")).unwrap().trim_end_matches('"').to_string();
        let mut list = Vec::new();
        if let Some(at) = table.find("dependencies = [") {
            for l in table[at..].lines().skip(1) {
                if l.starts_with(']') {
                    break;
                }
                let dep = l.trim().trim_matches(|c| c == '"' || c == ',');
                list.push(dep.split(' ').next().unwrap().to_string());
            }
        }
        deps.entry(name).or_default().extend(list);
    }
    assert!(deps.contains_key("metaview-core"), "Cargo.lock has metaview-core");
    // The lock file lists dev-dependencies too: the core's own (its tests') are no part of what a
    // firmware links, so the walk starts from its other dependencies.
    let manifest = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("core/Cargo.toml")).unwrap();
    let dev: Vec<&str> = manifest
        .split("[dev-dependencies]")
        .nth(1)
        .map(|section| section.split("\n[").next().unwrap_or(""))
        .unwrap_or("")
        .lines()
        .filter_map(|l| l.split(['=', '.']).next().map(str::trim))
        .filter(|name| !name.is_empty() && !name.starts_with('#'))
        .collect();
    assert!(dev.contains(&"proptest"), "the core's dev-dependencies were read: {dev:?}");
    let roots: Vec<String> = deps["metaview-core"].iter().filter(|d| !dev.contains(&d.as_str())).cloned().collect();
    let mut seen = BTreeSet::from(["metaview-core".to_string()]);
    let mut stack = roots;
    while let Some(n) = stack.pop() {
        if seen.insert(n.clone()) {
            stack.extend(deps.get(&n).cloned().unwrap_or_default());
        }
    }
    for host in HOST_CRATES {
        assert!(!seen.contains(*host), "metaview-core reaches {host}: {seen:?}");
    }
    assert!(seen.contains("libm") && seen.contains("heapless"), "the walk found the core's own dependencies: {seen:?}");
}

//! Data flows one way (sensors → estimation and vision → mission → guidance → link and arm →
//! devices; DESIGN.md): a module that imports its caller is a design smell. This reads the
//! sources and checks that no module names one of the modules above it in code (comments and
//! doc links are not imports).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// module → the modules it must never use (its callers, directly or further up).
const FORBIDDEN: &[(&str, &[&str])] = &[
    (
        "link",
        &[
            "guidance",
            "mission",
            "control",
            "daemon",
            "flightlog",
            "report",
            "arm",
        ],
    ),
    (
        "guidance",
        &["mission", "control", "daemon", "flightlog", "report"],
    ),
    ("mission", &["control", "daemon", "flightlog", "report"]),
    ("arm", &["mission", "guidance", "link", "control", "daemon"]),
    (
        "estimation",
        &["mission", "guidance", "link", "control", "daemon"],
    ),
    (
        "vision",
        &["mission", "guidance", "link", "control", "daemon", "arm"],
    ),
    (
        "config",
        &["mission", "guidance", "link", "control", "daemon"],
    ),
    (
        "frames",
        &["mission", "guidance", "link", "control", "daemon"],
    ),
    ("control", &["daemon"]),
];

fn sources(module: &str) -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let file = root.join(format!("{module}.rs"));
    let dir = root.join(module);
    let mut out = Vec::new();
    if file.is_file() {
        out.push(file);
    }
    let mut stack = vec![dir];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                out.push(p);
            }
        }
    }
    out
}

/// The `crate::X` names used in code (lines that are comments skipped; text after `//` cut).
fn used_modules(text: &str) -> BTreeSet<String> {
    let mut used = BTreeSet::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            rest = &rest[i + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                used.insert(name);
            }
        }
    }
    used
}

#[test]
fn no_module_imports_its_caller() {
    let mut problems = Vec::new();
    for (module, forbidden) in FORBIDDEN {
        let files = sources(module);
        assert!(!files.is_empty(), "no sources for module `{module}`");
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            for used in used_modules(&text) {
                if forbidden.contains(&used.as_str()) {
                    problems.push(format!(
                        "{} ({module}) uses crate::{used}",
                        f.strip_prefix(env!("CARGO_MANIFEST_DIR"))
                            .unwrap()
                            .display()
                    ));
                }
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_scan_sees_code_and_skips_comments() {
    let used = used_modules(
        "use crate::config::X;\n/// see [`crate::mission::Y`]\nlet a = crate::link::f(); // crate::daemon\n",
    );
    assert_eq!(
        used.into_iter().collect::<Vec<_>>(),
        vec!["config".to_string(), "link".to_string()]
    );
}

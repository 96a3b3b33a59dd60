//! The documentation: every relative link in the README and `docs/` resolves, and the pages
//! state what is true rather than when it was found.

use std::path::{Path, PathBuf};

/// The markdown pages a user reads first.
fn pages() -> Vec<PathBuf> {
    let mut pages = vec![PathBuf::from("README.md"), PathBuf::from("results/README.md")];
    for e in std::fs::read_dir("docs").unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            pages.push(p);
        }
    }
    pages
}

/// The targets of `[text](target)` links in `text`.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = text;
    while let Some(i) = rest.find("](") {
        rest = &rest[i + 2..];
        if let Some(end) = rest.find(')') {
            out.push(rest[..end].to_string());
        }
    }
    out
}

#[test]
fn every_relative_link_resolves() {
    let mut broken = Vec::new();
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for link in links(&text) {
            if link.contains("://") || link.starts_with('#') {
                continue;
            }
            let target = link.split('#').next().unwrap();
            let path = page.parent().unwrap_or(Path::new("")).join(target);
            if !path.exists() {
                broken.push(format!("{}: {link}", page.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links: {broken:?}");
}

/// Every text file of the project (sources, docs, results, recipes and configs), but this one.
fn project_texts() -> Vec<PathBuf> {
    let mut out = vec![PathBuf::from("README.md"), PathBuf::from("Cargo.toml")];
    let mut stack: Vec<PathBuf> =
        ["src", "tests", "benches", "examples", "docs", "results", "datasets", "envs", ".ci"].map(PathBuf::from).into();
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| ["md", "rs", "toml", "py"].iter().any(|t| x == *t))
                && !p.ends_with("tests/docs.rs")
            {
                out.push(p);
            }
        }
    }
    out
}

#[test]
fn the_readme_is_a_short_page_and_no_file_narrates_its_history() {
    let readme = std::fs::read_to_string("README.md").unwrap();
    assert!(readme.len() <= 12 * 1024, "README.md is {} bytes", readme.len());
    for file in project_texts() {
        let text = std::fs::read_to_string(&file).unwrap().to_lowercase();
        assert!(!text.contains("session"), "{} mentions work sessions", file.display());
    }
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        assert!(!text.contains("shared/specs"), "{} points outside the repository", page.display());
    }
}

/// The source files under `src/DIR`, with their text.
fn sources(dir: &str) -> Vec<(PathBuf, String)> {
    let mut out = Vec::new();
    let mut stack = vec![PathBuf::from("src").join(dir)];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                out.push((p, text));
            }
        }
    }
    out
}

/// Folders mirror the pipeline (sim → envs → policies → datasets → algorithms → evaluation →
/// CLI): code uses the layers below it, never those above (doc comments may point up).
#[test]
fn the_layers_use_only_the_layers_below() {
    let above = |layer: &str| -> &[&str] {
        match layer {
            "sim" | "envs" | "policies" | "nn" | "datasets" => &["crate::algorithms", "crate::pipeline", "crate::cli"],
            _ => &["crate::cli"],
        }
    };
    let mut offences = Vec::new();
    for layer in ["sim", "envs", "policies", "nn", "datasets", "algorithms", "evaluation"] {
        for (path, text) in sources(layer) {
            for (i, line) in text.lines().enumerate() {
                let code = line.trim_start();
                if code.starts_with("//") {
                    continue;
                }
                if let Some(up) = above(layer).iter().find(|u| code.contains(*u)) {
                    offences.push(format!("{}:{}: {up}", path.display(), i + 1));
                }
            }
        }
    }
    assert!(offences.is_empty(), "{offences:?}");
}

/// docs/zoo.md's table of levels is the one the manifest gives.
#[test]
fn the_zoo_table_is_generated_from_the_manifest() {
    let manifest = std::fs::read_to_string("datasets/policies/manifest.toml").unwrap();
    let page = std::fs::read_to_string("docs/zoo.md").unwrap();
    let start = page.find("<!-- zoo-table -->\n").expect("the table's start marker") + "<!-- zoo-table -->\n".len();
    let end = page.find("<!-- /zoo-table -->").expect("the table's end marker");
    assert_eq!(
        &page[start..end],
        offsafe::cli::zoo_table(&manifest).unwrap(),
        "regenerate it: cargo run --release --example zoo_table"
    );
}

//! The test tiers hold: every ignored test of the workspace says which tier it belongs to.
//!
//! `cargo test` (the fast tier) runs what is not ignored: no Python peer, no program we did not
//! write, nothing that takes more than a few seconds. The rest is `#[ignore = "long: ..."]`
//! (a mission, a real-time run, training) or `#[ignore = "peer: ..."]` (a Python peer or
//! another program: OpenCV, onnxruntime, pymavlink, Cyclone DDS, cavern, Chromium), and the
//! full suite (`bash scripts/test.sh`) runs them with `-- --include-ignored`.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    let mut entries: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// Each `#[ignore` attribute in `text` that does not name a tier, as (line, text).
fn untiered(text: &str) -> Vec<(usize, String)> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| l.trim_start().starts_with("#[ignore"))
        .filter(|(_, l)| {
            let l = l.trim_start();
            !(l.starts_with("#[ignore = \"long: ") || l.starts_with("#[ignore = \"peer: "))
        })
        .map(|(i, l)| (i + 1, l.trim().to_string()))
        .collect()
}

#[test]
fn every_ignored_test_names_its_tier() {
    let root = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("crates"), &mut files);
    assert!(files.len() > 50, "found only {} Rust files under {}", files.len(), root.join("crates").display());
    let mut bad = Vec::new();
    let mut tiered = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap_or_else(|e| panic!("read {}: {e}", f.display()));
        tiered += text.lines().filter(|l| l.trim_start().starts_with("#[ignore = \"")).count();
        for (line, attr) in untiered(&text) {
            bad.push(format!("{}:{line}: {attr}", f.strip_prefix(&root).unwrap_or(f).display()));
        }
    }
    assert!(
        bad.is_empty(),
        "ignored tests without a tier (`#[ignore = \"long: ...\"]` or `#[ignore = \"peer: ...\"]`):\n{}",
        bad.join("\n")
    );
    assert!(tiered > 0, "no tiered test found: the scan is looking in the wrong place");
}

#[test]
fn the_scan_finds_untiered_attributes() {
    let text = "#[test]\n#[ignore]\nfn a() {}\n#[ignore = \"slow\"]\nfn b() {}\n    #[ignore = \"long: a mission\"]\n#[ignore = \"peer: OpenCV\"]\n";
    let found = untiered(text);
    assert_eq!(found.iter().map(|(l, _)| *l).collect::<Vec<_>>(), vec![2, 4], "{found:?}");
}

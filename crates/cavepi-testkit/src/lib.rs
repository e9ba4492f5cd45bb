//! Test support shared by the peer tests: which Python runs the peers, under one policy.
//!
//! The interpreter is `$CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python` (the test
//! script creates it), else `python3`. When there is no Python, or a peer module is missing,
//! the test FAILS with the install command. A peer test never passes quietly.
#![deny(missing_docs)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (two levels above a crate's manifest directory).
pub fn workspace_root(manifest_dir: &str) -> PathBuf {
    let root = Path::new(manifest_dir).join("../..");
    root.canonicalize().unwrap_or(root)
}

/// The interpreter that has `modules` (Python import names, comma separated, e.g.
/// `"cv2, numpy"`).
///
/// Panics, naming `pip_packages` in the install command, when there is no Python, when the
/// modules do not import, or when `$CAVEPI_PYTHON` names something that cannot run.
pub fn peer_python(manifest_dir: &str, modules: &str, pip_packages: &str) -> PathBuf {
    let root = workspace_root(manifest_dir);
    let explicit = std::env::var_os("CAVEPI_PYTHON").map(PathBuf::from);
    let venv = root.join(".venv/bin/python");
    let python = match explicit.clone() {
        Some(p) => p,
        None if venv.exists() => venv,
        None => PathBuf::from("python3"),
    };
    match Command::new(&python).args(["-c", &format!("import {modules}")]).output() {
        Ok(o) if o.status.success() => python,
        Ok(o) => panic!(
            "{} cannot import {modules} ({}). Install with:\n  cd {} && python3 -m venv .venv && .venv/bin/pip install {pip_packages}\n(or run `bash scripts/test.sh`, or point CAVEPI_PYTHON at an interpreter that has them)",
            python.display(),
            String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or(""),
            root.display()
        ),
        Err(e) if explicit.is_some() => panic!("CAVEPI_PYTHON={} cannot be run: {e}", python.display()),
        Err(e) => panic!(
            "FAIL: no Python to run the peer {modules} with ({}: {e}); run `bash scripts/test.sh` (it creates {}) or set CAVEPI_PYTHON",
            python.display(),
            root.join(".venv").display()
        ),
    }
}

/// A fresh, unique temporary directory for one test.
pub fn temp_dir(tag: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let d = std::env::temp_dir().join(format!("cavepi-{tag}-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&d).expect("create temp dir");
    d
}

/// Re-runs the calling test `test_name` (its own binary, `--include-ignored`) inside a private
/// user and network namespace (`unshare -rn`: only `lo`, up, with multicast routed to it), so
/// DDS discovery never leaves the machine; `child_env` is set to 1 there, where the test does
/// its work and prints `CHILD OK`. `envs` are passed on. Panics with the child's output when it
/// failed.
pub fn rerun_in_netns(test_name: &str, child_env: &str, envs: &[(&str, &std::ffi::OsStr)]) {
    let exe = std::env::current_exe().expect("the test binary");
    let out = Command::new("unshare")
        .args(["-rn", "sh", "-c", "ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\""])
        .arg(&exe)
        .args([test_name, "--exact", "--include-ignored", "--nocapture", "--test-threads=1"])
        .env(child_env, "1")
        .envs(envs.iter().copied())
        .output()
        .expect("run unshare (util-linux) for a private network namespace");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "the namespaced run failed ({}):\n{stdout}\n{stderr}", out.status);
    assert!(stdout.contains("CHILD OK") && stdout.contains("1 passed"), "{stdout}\n{stderr}");
}

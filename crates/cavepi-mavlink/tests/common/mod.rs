//! Shared by the peer tests: the peer scripts' location and a bounded child process run.

#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Child, Output};
use std::time::{Duration, Instant};

/// `tests/peers/NAME` in the workspace.
pub fn peer_script(name: &str) -> PathBuf {
    cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers").join(name)
}

/// Waits for `child` at most `limit`, killing it after that; returns its output.
pub fn wait_bounded(mut child: Child, limit: Duration) -> Output {
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > limit {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

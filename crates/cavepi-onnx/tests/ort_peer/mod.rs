//! The onnxruntime peer for the test binaries: unless ORT_DYLIB_PATH names the library, the
//! Python whose `onnxruntime` package provides it is chosen by the project's one policy
//! (`cavepi-testkit`: `$CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`)
//! and handed to the library's search as `CAVEPI_PYTHON`. A peer that cannot run FAILS.

use std::sync::Once;

/// Call first in every test that loads onnxruntime (before any other thread reads the
/// environment).
pub fn ensure() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("ORT_DYLIB_PATH").is_some_and(|p| !p.is_empty()) {
            return;
        }
        // Panics with the install command where Python lacks onnxruntime.
        let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "onnxruntime", "onnxruntime==1.32.0");
        // Edition 2021: safe; runs once, before this process loads onnxruntime.
        std::env::set_var("CAVEPI_PYTHON", python);
    });
}

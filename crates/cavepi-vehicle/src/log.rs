//! `run-log.jsonl`: one JSON object per hop, `{"t_s", "hop", "data"}` (docs/sitl.md).

use anyhow::{Context, Result};
use serde_json::json;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The run log. A write error is kept and reported by [`RunLog::finish`], so a full disk
/// never stops the vehicle's shutdown.
pub struct RunLog {
    w: Box<dyn Write + Send>,
    path: PathBuf,
    err: Option<std::io::Error>,
}

impl RunLog {
    /// Creates (truncates) `path`.
    pub fn create(path: &Path) -> Result<Self> {
        let file = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
        Ok(Self { w: Box::new(std::io::BufWriter::new(file)), path: path.to_path_buf(), err: None })
    }

    /// A log into any writer (`name` for messages).
    pub fn to_writer(w: Box<dyn Write + Send>, name: &str) -> Self {
        Self { w, path: PathBuf::from(name), err: None }
    }

    /// One line: time (s, 0.1 ms resolution), the hop's name and its data.
    pub fn put(&mut self, t_s: f64, hop: &str, data: serde_json::Value) {
        let line = json!({ "t_s": (t_s * 1e4).round() / 1e4, "hop": hop, "data": data });
        if let Err(e) = writeln!(self.w, "{line}") {
            self.err.get_or_insert(e);
        }
    }

    /// Flushes; the first write error, if any.
    pub fn finish(mut self) -> Result<()> {
        let r = self.w.flush();
        if let Some(e) = self.err.take() {
            return Err(e).with_context(|| format!("cannot write {}", self.path.display()));
        }
        r.with_context(|| format!("cannot write {}", self.path.display()))
    }
}

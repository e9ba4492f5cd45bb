//! One run log written by several threads, and a tap that sees every line: the control loop's
//! `RunLog` writes through a [`TapWriter`], so the node republishes the loop's hops
//! (telemetry, guidance, command) as topics without a second path through the loop.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The log file, shared; each writer hands it whole lines.
pub type SharedFile = Arc<Mutex<BufWriter<File>>>;

/// Creates (truncates) the shared file.
pub fn create(path: &Path) -> anyhow::Result<SharedFile> {
    use anyhow::Context;
    let f = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    Ok(Arc::new(Mutex::new(BufWriter::new(f))))
}

/// A line callback.
pub type Tap = Box<dyn FnMut(&[u8]) + Send>;

/// Collects bytes into lines; writes each whole line to the shared file, then shows it to the
/// tap (outside the file's lock, so the tap may write lines of its own).
pub struct TapWriter {
    file: SharedFile,
    buf: Vec<u8>,
    tap: Option<Tap>,
}

impl TapWriter {
    /// A writer into `file`, with a tap or none.
    pub fn new(file: SharedFile, tap: Option<Tap>) -> Self {
        Self { file, buf: Vec::new(), tap }
    }
}

impl Write for TapWriter {
    fn write(&mut self, b: &[u8]) -> io::Result<usize> {
        self.buf.extend_from_slice(b);
        while let Some(i) = self.buf.iter().position(|&c| c == b'\n') {
            let line: Vec<u8> = self.buf.drain(..=i).collect();
            self.file.lock().unwrap_or_else(|p| p.into_inner()).write_all(&line)?;
            if let Some(t) = self.tap.as_mut() {
                t(&line[..line.len() - 1]);
            }
        }
        Ok(b.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        self.file.lock().unwrap_or_else(|p| p.into_inner()).flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_reach_the_file_whole_and_the_tap_in_order() {
        let dir = std::env::temp_dir().join(format!("cavepi-logtap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("log.jsonl");
        let file = create(&path).unwrap();
        let seen = Arc::new(Mutex::new(Vec::<String>::new()));
        let s = seen.clone();
        let mut a = TapWriter::new(
            file.clone(),
            Some(Box::new(move |l| s.lock().unwrap().push(String::from_utf8_lossy(l).into()))),
        );
        let mut b = TapWriter::new(file, None);
        a.write_all(b"one").unwrap();
        b.write_all(b"two\n").unwrap();
        a.write_all(b"\nthree\n").unwrap();
        a.flush().unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "two\none\nthree\n");
        assert_eq!(*seen.lock().unwrap(), vec!["one".to_string(), "three".to_string()]);
    }
}

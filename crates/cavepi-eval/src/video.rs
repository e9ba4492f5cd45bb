//! Frames from files: still images, folders of them and videos (decoded to RGB by an ffmpeg
//! child process), in the order given.
//!
//! * [`expand_inputs`]: files, folders (their images, sorted by name) and videos as a list of
//!   [`Input`]s.
//! * [`VideoFrames`]: one video's frames; [`find_ffmpeg`] says which ffmpeg decodes them.
//! * [`InputFrames`]: every frame of a list of inputs, one after the other.

use crate::images::{load_rgb, ImageError};
use cavepi_core::messages::RgbImage;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};

/// File extensions (lower case) read as still images.
pub const IMAGE_EXT: &[&str] = &["png", "jpg", "jpeg"];
/// File extensions (lower case) read as videos.
pub const VIDEO_EXT: &[&str] = &["mp4", "avi", "mkv", "mov", "webm", "m4v", "mjpeg", "mpg"];

/// Reading frames from files failed.
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    /// A path given as input could not be read.
    #[error("cannot read {path}")]
    Read {
        /// The path.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A folder could not be listed.
    #[error("cannot list {path}")]
    List {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// A folder given as input holds no images.
    #[error("{path}: no images (.png, .jpg) in this folder")]
    NoImages {
        /// The folder.
        path: PathBuf,
    },
    /// An empty list of inputs.
    #[error("no input given")]
    NoInput,
    /// `$CAVEPI_FFMPEG` names no file.
    #[error("CAVEPI_FFMPEG={path} is not a file")]
    FfmpegNotAFile {
        /// The variable's value.
        path: PathBuf,
    },
    /// No ffmpeg was found anywhere [`find_ffmpeg`] looks.
    #[error(
        "video input needs ffmpeg: install it (`apt install ffmpeg` or `pip install imageio-ffmpeg`) or set CAVEPI_FFMPEG"
    )]
    NoFfmpeg,
    /// A video path that is not a file.
    #[error("{path}: no such video file")]
    NoVideo {
        /// The path.
        path: PathBuf,
    },
    /// ffmpeg could not be started.
    #[error("cannot run {program}")]
    Run {
        /// The ffmpeg program.
        program: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// ffmpeg finds no video stream in the file.
    #[error("{path}: ffmpeg finds no video stream in it ({last_line})")]
    NoVideoStream {
        /// The video file.
        path: PathBuf,
        /// The last line ffmpeg wrote, its reason.
        last_line: String,
    },
    /// Reading the decoded frames from ffmpeg failed.
    #[error("reading ffmpeg's output")]
    Pipe(#[source] std::io::Error),
    /// Waiting for ffmpeg to end failed.
    #[error(transparent)]
    Wait(std::io::Error),
    /// ffmpeg ended with an error.
    #[error("{path}: ffmpeg failed ({status}): {stderr}")]
    FfmpegFailed {
        /// The video file.
        path: PathBuf,
        /// ffmpeg's exit status.
        status: std::process::ExitStatus,
        /// What ffmpeg wrote to its standard error, trimmed.
        stderr: String,
    },
    /// The video ended inside a frame.
    #[error("{path}: the last frame is truncated ({got} of {expected} bytes)")]
    Truncated {
        /// The video file.
        path: PathBuf,
        /// Bytes of the last frame read.
        got: usize,
        /// Bytes of a whole frame.
        expected: usize,
    },
    /// A still image could not be read.
    #[error(transparent)]
    Image(#[from] ImageError),
}

/// The lower-case extension of `p`, empty without one.
fn ext_of(p: &Path) -> String {
    p.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

/// Whether `p` is a file with an image extension ([`IMAGE_EXT`]).
pub fn is_image_file(p: &Path) -> bool {
    p.is_file() && IMAGE_EXT.contains(&ext_of(p).as_str())
}

/// The image files of folder `dir` ([`is_image_file`]), sorted by name.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>, FramesError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| FramesError::List { path: dir.to_path_buf(), source })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|f| is_image_file(f))
        .collect();
    files.sort();
    Ok(files)
}

/// One thing to read frames from.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A still image.
    Image(PathBuf),
    /// A video file (decoded by ffmpeg).
    Video(PathBuf),
}

/// Files, folders (their images, sorted by name) and videos (by extension, [`VIDEO_EXT`]),
/// in the order given; any other file is taken as an image.
pub fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<Input>, FramesError> {
    let mut out = Vec::new();
    for p in inputs {
        let meta = std::fs::metadata(p).map_err(|source| FramesError::Read { path: p.clone(), source })?;
        if meta.is_dir() {
            let files = list_images(p)?;
            if files.is_empty() {
                return Err(FramesError::NoImages { path: p.clone() });
            }
            out.extend(files.into_iter().map(Input::Image));
        } else if VIDEO_EXT.contains(&ext_of(p).as_str()) {
            out.push(Input::Video(p.clone()));
        } else {
            out.push(Input::Image(p.clone()));
        }
    }
    if out.is_empty() {
        return Err(FramesError::NoInput);
    }
    Ok(out)
}

/// The ffmpeg program: $CAVEPI_FFMPEG, `ffmpeg` on PATH, else the one the `imageio-ffmpeg`
/// Python package ships (through $CAVEPI_PYTHON or python3).
pub fn find_ffmpeg() -> Result<PathBuf, FramesError> {
    if let Some(p) = std::env::var_os("CAVEPI_FFMPEG") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        return Err(FramesError::FfmpegNotAFile { path: p });
    }
    if let Some(path) = std::env::var_os("PATH") {
        for dir in std::env::split_paths(&path) {
            let c = dir.join("ffmpeg");
            if c.is_file() {
                return Ok(c);
            }
        }
    }
    let py = std::env::var_os("CAVEPI_PYTHON").unwrap_or_else(|| "python3".into());
    if let Ok(o) =
        Command::new(&py).args(["-c", "import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())"]).output()
    {
        let p = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
        if o.status.success() && p.is_file() {
            return Ok(p);
        }
    }
    Err(FramesError::NoFfmpeg)
}

/// `640x480` from ffmpeg's description of the first video stream.
fn parse_ffmpeg_size(stderr: &str) -> Option<(u32, u32)> {
    let line = stderr.lines().find(|l| l.contains("Stream #") && l.contains("Video:"))?;
    for tok in line.split([',', ' ']) {
        if let Some((w, h)) = tok.split_once('x') {
            if let (Ok(w), Ok(h)) = (w.parse::<u32>(), h.parse::<u32>()) {
                if w > 0 && h > 0 {
                    return Some((w, h));
                }
            }
        }
    }
    None
}

/// A video decoded to RGB frames by an ffmpeg child process (killed when this is dropped).
pub struct VideoFrames {
    child: Child,
    stdout: ChildStdout,
    width_px: u32,
    height_px: u32,
    path: PathBuf,
}

impl VideoFrames {
    /// Start decoding `path` (its size from ffmpeg's description of its first video stream).
    pub fn open(path: &Path) -> Result<Self, FramesError> {
        if !path.is_file() {
            return Err(FramesError::NoVideo { path: path.to_path_buf() });
        }
        let ffmpeg = find_ffmpeg()?;
        let run_error = |source| FramesError::Run { program: ffmpeg.clone(), source };
        let probe = Command::new(&ffmpeg).args(["-hide_banner", "-i"]).arg(path).output().map_err(run_error)?;
        let text = String::from_utf8_lossy(&probe.stderr);
        let Some((width_px, height_px)) = parse_ffmpeg_size(&text) else {
            let last_line = text.lines().last().unwrap_or("").trim().to_string();
            return Err(FramesError::NoVideoStream { path: path.to_path_buf(), last_line });
        };
        let mut child = Command::new(&ffmpeg)
            .args(["-hide_banner", "-loglevel", "error", "-i"])
            .arg(path)
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(run_error)?;
        let stdout = child.stdout.take().expect("ffmpeg's stdout is piped");
        Ok(Self { child, stdout, width_px, height_px, path: path.to_path_buf() })
    }

    /// The next frame, `None` at the end.
    pub fn next_frame(&mut self) -> Result<Option<RgbImage>, FramesError> {
        let mut img = RgbImage::new(self.width_px, self.height_px);
        let mut got = 0;
        while got < img.data.len() {
            let n = self.stdout.read(&mut img.data[got..]).map_err(FramesError::Pipe)?;
            if n == 0 {
                break;
            }
            got += n;
        }
        if got == 0 {
            let status = self.child.wait().map_err(FramesError::Wait)?;
            if !status.success() {
                let mut err = String::new();
                if let Some(mut e) = self.child.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                let stderr = err.trim().to_string();
                return Err(FramesError::FfmpegFailed { path: self.path.clone(), status, stderr });
            }
            return Ok(None);
        }
        if got < img.data.len() {
            return Err(FramesError::Truncated { path: self.path.clone(), got, expected: img.data.len() });
        }
        Ok(Some(img))
    }
}

impl Drop for VideoFrames {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every frame of a list of inputs, in order: each image once, then each video's frames.
pub struct InputFrames {
    inputs: std::vec::IntoIter<Input>,
    video: Option<VideoFrames>,
}

impl InputFrames {
    /// The frames of `inputs`, in order.
    pub fn new(inputs: Vec<Input>) -> Self {
        Self { inputs: inputs.into_iter(), video: None }
    }

    /// The next frame, `None` after the last input.
    pub fn next_frame(&mut self) -> Result<Option<RgbImage>, FramesError> {
        loop {
            if let Some(v) = self.video.as_mut() {
                match v.next_frame()? {
                    Some(img) => return Ok(Some(img)),
                    None => self.video = None,
                }
            }
            match self.inputs.next() {
                None => return Ok(None),
                Some(Input::Image(p)) => return Ok(Some(load_rgb(&p)?)),
                Some(Input::Video(p)) => self.video = Some(VideoFrames::open(&p)?),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ffmpeg_size_is_parsed() {
        let s = "Input #0, avi, from 'a.avi':\n  Stream #0:0: Video: mjpeg (Baseline) (MJPG / 0x47504A4D), yuvj420p(pc, bt470bg/unknown/unknown), 640x480 [SAR 1:1 DAR 4:3], 30 fps";
        assert_eq!(parse_ffmpeg_size(s), Some((640, 480)));
        assert_eq!(parse_ffmpeg_size("Stream #0:0: Audio: aac, 44100 Hz"), None);
    }
}

//! V4L2 capture for CavePI's USB cameras, with hand-written bindings over `libc` (no bindgen,
//! so it cross-compiles for the Pi / Jetson without libclang).
//!
//! [`Camera::open`] opens a device by path (`/dev/video0`) or index (`0`, see [`device_path`]),
//! checks `VIDIOC_QUERYCAP` (video capture and streaming I/O), lists the formats
//! (`VIDIOC_ENUM_FMT`), sets 640 x 480 in YUYV or MJPG (`VIDIOC_S_FMT`, whichever the device
//! offers, YUYV first) and 30 frames/s (`VIDIOC_S_PARM`), keeping what the driver actually set,
//! then streams through mmap'ed buffers (`REQBUFS`, `QUERYBUF`, `mmap`, `QBUF`, `STREAMON`).
//! [`Camera::next_frame`] polls with a timeout, dequeues a buffer, converts it to RGB8
//! ([`convert`]) and queues it again; dropping the camera stops the stream and unmaps the
//! buffers. [`open_with_retries`] is the authors' retry loop.
//!
//! The layouts are in [`sys`] (checked against `<linux/videodev2.h>` by `tests/layout_peer.rs`);
//! all `unsafe` is in the private `raw` module.
#![deny(unsafe_code)]

pub mod convert;
#[allow(unsafe_code)]
mod raw;
pub mod sys;

use std::fs::File;
use std::io;
use std::os::fd::{AsFd, BorrowedFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// What went wrong, naming the device and, where there is one, the ioctl.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// `open(2)` failed (no such device, permissions, ...).
    #[error("{}: cannot open: {source}", device.display())]
    Open {
        /// The device path.
        device: PathBuf,
        /// The OS error.
        source: io::Error,
    },
    /// `VIDIOC_QUERYCAP` was refused: a regular file, `/dev/null`, a tty, ...
    #[error("{}: not a V4L2 device (VIDIOC_QUERYCAP: {source})", device.display())]
    NotV4l2 {
        /// The device path.
        device: PathBuf,
        /// Usually ENOTTY ("Inappropriate ioctl for device").
        source: io::Error,
    },
    /// A V4L2 device, but not one that captures video with streaming I/O (a metadata node, an
    /// output device, a radio, ...).
    #[error("{}: not a V4L2 capture device: {missing} missing (device caps {caps:#010x}, card {card:?})", device.display())]
    NotCapture {
        /// The device path.
        device: PathBuf,
        /// The missing capability names.
        missing: String,
        /// The device's capabilities.
        caps: u32,
        /// The card name.
        card: String,
    },
    /// An ioctl failed.
    #[error("{}: {ioctl} failed: {source}", device.display())]
    Ioctl {
        /// The device path.
        device: PathBuf,
        /// The ioctl, e.g. `VIDIOC_S_FMT`.
        ioctl: &'static str,
        /// The OS error (EIO / ENODEV once the camera is unplugged).
        source: io::Error,
    },
    /// The device offers neither YUYV nor MJPG / JPEG.
    #[error("{}: offers none of YUYV, MJPG, JPEG (offers: {offered})", device.display())]
    NoFormat {
        /// The device path.
        device: PathBuf,
        /// The fourccs it offers.
        offered: String,
    },
    /// The driver answered `VIDIOC_S_FMT` with a format we cannot convert.
    #[error("{}: asked for {asked}, the driver set {got}", device.display())]
    FormatRefused {
        /// The device path.
        device: PathBuf,
        /// What we asked for.
        asked: String,
        /// What the driver set.
        got: String,
    },
    /// `mmap` of a driver buffer failed.
    #[error("{}: mmap of buffer {index} ({len} bytes) failed: {source}", device.display())]
    Mmap {
        /// The device path.
        device: PathBuf,
        /// Buffer index.
        index: u32,
        /// Its length.
        len: u32,
        /// The OS error.
        source: io::Error,
    },
    /// No frame within the timeout.
    #[error("{}: no frame within {timeout:?}", device.display())]
    Timeout {
        /// The device path.
        device: PathBuf,
        /// The timeout.
        timeout: Duration,
    },
    /// A frame could not be converted to RGB.
    #[error("{}: frame {sequence}: {why}", device.display())]
    Convert {
        /// The device path.
        device: PathBuf,
        /// The driver's frame sequence number.
        sequence: u32,
        /// What did not fit.
        why: String,
    },
    /// A device specification that is neither a path nor an index.
    #[error("{spec:?}: not a V4L2 device path or index (expected /dev/videoN, N, or a path)")]
    BadSpec {
        /// The text given.
        spec: String,
    },
}

impl Error {
    /// The OS error underneath, if any.
    pub fn os_error(&self) -> Option<&io::Error> {
        match self {
            Error::Open { source, .. }
            | Error::NotV4l2 { source, .. }
            | Error::Ioctl { source, .. }
            | Error::Mmap { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// `N` -> `/dev/videoN`; anything else is taken as a path (`/dev/video0`,
/// `/dev/v4l/by-id/usb-...-video-index0`).
pub fn device_path(spec: &str) -> Result<PathBuf, Error> {
    let spec = spec.trim();
    if spec.is_empty() {
        return Err(Error::BadSpec { spec: spec.into() });
    }
    if spec.bytes().all(|b| b.is_ascii_digit()) {
        let n: u32 = spec.parse().map_err(|_| Error::BadSpec { spec: spec.into() })?;
        return Ok(PathBuf::from(format!("/dev/video{n}")));
    }
    Ok(PathBuf::from(spec))
}

/// A fourcc as text: `YUYV`, `MJPG`, or hex when it is not printable.
pub fn fourcc_str(code: u32) -> String {
    let b = code.to_le_bytes();
    if b.iter().all(|c| c.is_ascii_graphic() || *c == b' ') {
        String::from_utf8_lossy(&b).trim_end().to_string()
    } else {
        format!("{code:#010x}")
    }
}

fn cstr(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

/// What `VIDIOC_QUERYCAP` said.
#[derive(Debug, Clone)]
pub struct Capabilities {
    /// Driver name (`uvcvideo`).
    pub driver: String,
    /// Card name (the camera's product string).
    pub card: String,
    /// Bus (`usb-0000:01:00.0-1.2`).
    pub bus_info: String,
    /// Kernel version the driver reports, `(major, minor, patch)`.
    pub version: (u32, u32, u32),
    /// Capabilities of the whole physical device.
    pub capabilities: u32,
    /// Capabilities of this node (`device_caps` when `V4L2_CAP_DEVICE_CAPS`, else
    /// `capabilities`).
    pub device_caps: u32,
}

/// One format of `VIDIOC_ENUM_FMT`.
#[derive(Debug, Clone)]
pub struct FormatDesc {
    /// The fourcc.
    pub fourcc: u32,
    /// The driver's description.
    pub description: String,
    /// Compressed (`V4L2_FMT_FLAG_COMPRESSED`).
    pub compressed: bool,
}

/// The format the driver actually set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Negotiated {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// The fourcc (YUYV, MJPG or JPEG).
    pub fourcc: u32,
    /// Bytes per row (YUYV).
    pub bytesperline: u32,
    /// Largest frame, bytes.
    pub sizeimage: u32,
    /// The frame interval, s, as `(numerator, denominator)`, when the driver has one
    /// (`VIDIOC_G_PARM` / `S_PARM` with `V4L2_CAP_TIMEPERFRAME`).
    pub time_per_frame: Option<(u32, u32)>,
}

impl Negotiated {
    /// Frames per second, when the driver set a frame interval.
    pub fn fps(&self) -> Option<f64> {
        self.time_per_frame.filter(|&(n, d)| n > 0 && d > 0).map(|(n, d)| d as f64 / n as f64)
    }
}

impl std::fmt::Display for Negotiated {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}x{} {} (bytesperline {}, sizeimage {})",
            self.width,
            self.height,
            fourcc_str(self.fourcc),
            self.bytesperline,
            self.sizeimage
        )?;
        match self.fps() {
            Some(fps) => write!(f, " at {fps:.2} fps"),
            None => write!(f, ", frame rate not settable"),
        }
    }
}

/// What to ask the device for.
#[derive(Debug, Clone)]
pub struct Config {
    /// Width, px (640).
    pub width: u32,
    /// Height, px (480).
    pub height: u32,
    /// Frames per second (30).
    pub fps: u32,
    /// Formats in order of preference; the first the device offers is asked for
    /// (YUYV, MJPG, JPEG).
    pub prefer: Vec<u32>,
    /// Driver buffers to request (4).
    pub buffers: u32,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            fps: 30,
            prefer: vec![sys::V4L2_PIX_FMT_YUYV, sys::V4L2_PIX_FMT_MJPEG, sys::V4L2_PIX_FMT_JPEG],
            buffers: 4,
        }
    }
}

/// One captured frame.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// RGB8, row-major, top row first.
    pub rgb: Vec<u8>,
    /// The buffer's timestamp (`v4l2_buffer.timestamp`).
    pub timestamp: Duration,
    /// Whether that timestamp is `CLOCK_MONOTONIC` (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`, the
    /// usual case with uvcvideo).
    pub monotonic: bool,
    /// The driver's frame counter (gaps are dropped frames).
    pub sequence: u32,
}

/// An open, streaming V4L2 capture device.
pub struct Camera {
    // field order: the mappings go before the file closes
    buffers: Vec<raw::Mmap>,
    file: File,
    device: PathBuf,
    caps: Capabilities,
    formats: Vec<FormatDesc>,
    format: Negotiated,
    streaming: bool,
}

impl std::fmt::Debug for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Camera").field("device", &self.device).field("format", &self.format).finish()
    }
}

const BUF_TYPE: u32 = sys::V4L2_BUF_TYPE_VIDEO_CAPTURE;

impl Camera {
    /// Opens `device` (a path; see [`device_path`] for indices), negotiates the format and
    /// starts streaming.
    pub fn open(device: impl AsRef<Path>, cfg: &Config) -> Result<Self, Error> {
        let device = device.as_ref().to_path_buf();
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(&device)
            .map_err(|source| Error::Open { device: device.clone(), source })?;
        let fd = file.as_fd();
        let ioctl_err = |ioctl: &'static str| {
            let device = device.clone();
            move |source| Error::Ioctl { device, ioctl, source }
        };

        let mut cap: sys::v4l2_capability = raw::zeroed();
        raw::ioctl(fd, sys::VIDIOC_QUERYCAP, &mut cap)
            .map_err(|source| Error::NotV4l2 { device: device.clone(), source })?;
        let node_caps =
            if cap.capabilities & sys::V4L2_CAP_DEVICE_CAPS != 0 { cap.device_caps } else { cap.capabilities };
        let caps = Capabilities {
            driver: cstr(&cap.driver),
            card: cstr(&cap.card),
            bus_info: cstr(&cap.bus_info),
            version: (cap.version >> 16, (cap.version >> 8) & 0xff, cap.version & 0xff),
            capabilities: cap.capabilities,
            device_caps: node_caps,
        };
        let missing: Vec<&str> =
            [(sys::V4L2_CAP_VIDEO_CAPTURE, "V4L2_CAP_VIDEO_CAPTURE"), (sys::V4L2_CAP_STREAMING, "V4L2_CAP_STREAMING")]
                .into_iter()
                .filter(|(bit, _)| node_caps & bit == 0)
                .map(|(_, name)| name)
                .collect();
        if !missing.is_empty() {
            return Err(Error::NotCapture { device, missing: missing.join(" and "), caps: node_caps, card: caps.card });
        }

        let formats = enum_formats(fd).map_err(ioctl_err("VIDIOC_ENUM_FMT"))?;
        let Some(&want) = cfg.prefer.iter().find(|p| formats.iter().any(|f| f.fourcc == **p)) else {
            let offered = formats.iter().map(|f| fourcc_str(f.fourcc)).collect::<Vec<_>>().join(", ");
            return Err(Error::NoFormat {
                device,
                offered: if offered.is_empty() { "nothing".into() } else { offered },
            });
        };

        let mut f: sys::v4l2_format = raw::zeroed();
        f.type_ = BUF_TYPE;
        raw::set_pix(
            &mut f,
            sys::v4l2_pix_format {
                width: cfg.width,
                height: cfg.height,
                pixelformat: want,
                field: sys::V4L2_FIELD_ANY,
                ..Default::default()
            },
        );
        raw::ioctl(fd, sys::VIDIOC_S_FMT, &mut f).map_err(ioctl_err("VIDIOC_S_FMT"))?;
        let pix = raw::pix(&f);
        let convertible = [sys::V4L2_PIX_FMT_YUYV, sys::V4L2_PIX_FMT_MJPEG, sys::V4L2_PIX_FMT_JPEG];
        if !convertible.contains(&pix.pixelformat) || pix.width == 0 || pix.height == 0 {
            return Err(Error::FormatRefused {
                device,
                asked: format!("{}x{} {}", cfg.width, cfg.height, fourcc_str(want)),
                got: format!("{}x{} {}", pix.width, pix.height, fourcc_str(pix.pixelformat)),
            });
        }

        // 30 fps, when the driver lets us set the frame interval
        let mut parm: sys::v4l2_streamparm = raw::zeroed();
        parm.type_ = BUF_TYPE;
        let mut time_per_frame = None;
        if raw::ioctl(fd, sys::VIDIOC_G_PARM, &mut parm).is_ok()
            && raw::capture(&parm).capability & sys::V4L2_CAP_TIMEPERFRAME != 0
        {
            let mut c = raw::capture(&parm);
            c.timeperframe = sys::v4l2_fract { numerator: 1, denominator: cfg.fps.max(1) };
            parm.parm.capture = c;
            raw::ioctl(fd, sys::VIDIOC_S_PARM, &mut parm).map_err(ioctl_err("VIDIOC_S_PARM"))?;
            let t = raw::capture(&parm).timeperframe;
            time_per_frame = Some((t.numerator, t.denominator));
        }
        let format = Negotiated {
            width: pix.width,
            height: pix.height,
            fourcc: pix.pixelformat,
            bytesperline: pix.bytesperline,
            sizeimage: pix.sizeimage,
            time_per_frame,
        };

        // mmap streaming
        let mut req = sys::v4l2_requestbuffers {
            count: cfg.buffers.max(2),
            type_: BUF_TYPE,
            memory: sys::V4L2_MEMORY_MMAP,
            ..Default::default()
        };
        raw::ioctl(fd, sys::VIDIOC_REQBUFS, &mut req).map_err(ioctl_err("VIDIOC_REQBUFS"))?;
        if req.count == 0 {
            return Err(Error::Ioctl {
                device,
                ioctl: "VIDIOC_REQBUFS",
                source: io::Error::new(io::ErrorKind::OutOfMemory, "the driver granted 0 buffers"),
            });
        }
        let mut buffers = Vec::with_capacity(req.count as usize);
        for index in 0..req.count {
            let mut b = new_buffer(index);
            raw::ioctl(fd, sys::VIDIOC_QUERYBUF, &mut b).map_err(ioctl_err("VIDIOC_QUERYBUF"))?;
            let map = raw::Mmap::new(fd, b.length as usize, raw::buf_offset(&b)).map_err(|source| Error::Mmap {
                device: device.clone(),
                index,
                len: b.length,
                source,
            })?;
            buffers.push(map);
        }
        let mut cam = Camera { buffers, file, device: device.clone(), caps, formats, format, streaming: false };
        for index in 0..req.count {
            let mut b = new_buffer(index);
            raw::ioctl(cam.fd(), sys::VIDIOC_QBUF, &mut b).map_err(ioctl_err("VIDIOC_QBUF"))?;
        }
        let mut ty = BUF_TYPE as std::ffi::c_int;
        raw::ioctl(cam.fd(), sys::VIDIOC_STREAMON, &mut ty).map_err(ioctl_err("VIDIOC_STREAMON"))?;
        cam.streaming = true;
        Ok(cam)
    }

    fn fd(&self) -> BorrowedFd<'_> {
        self.file.as_fd()
    }

    /// The device path.
    pub fn device(&self) -> &Path {
        &self.device
    }
    /// What `VIDIOC_QUERYCAP` said.
    pub fn capabilities(&self) -> &Capabilities {
        &self.caps
    }
    /// The formats the device offers.
    pub fn formats(&self) -> &[FormatDesc] {
        &self.formats
    }
    /// The format the driver set.
    pub fn format(&self) -> Negotiated {
        self.format
    }
    /// Driver buffers in use.
    pub fn buffer_count(&self) -> usize {
        self.buffers.len()
    }

    /// Waits up to `timeout` for the next frame and converts it to RGB8. A frame the driver
    /// marks corrupt (`V4L2_BUF_FLAG_ERROR`) is skipped. Once the camera is unplugged this
    /// returns `Error::Ioctl` (`VIDIOC_DQBUF` with EIO or ENODEV: the driver fails the queue).
    pub fn next_frame(&mut self, timeout: Duration) -> Result<Frame, Error> {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            let ms = left.as_millis().min(i32::MAX as u128) as i32;
            let ev = raw::poll_in(self.fd(), ms).map_err(|source| self.err("poll", source))?;
            let Some(ev) = ev else {
                return Err(Error::Timeout { device: self.device.clone(), timeout });
            };
            if ev & libc::POLLNVAL != 0 {
                return Err(self.err("poll", io::Error::from_raw_os_error(libc::EBADF)));
            }
            // POLLIN, or POLLERR after an unplug: DQBUF says which (ENODEV, EPIPE, EIO ...)
            let mut b = new_buffer(0);
            match raw::ioctl(self.fd(), sys::VIDIOC_DQBUF, &mut b) {
                Ok(()) => {}
                Err(e) if e.kind() == io::ErrorKind::WouldBlock && ev & libc::POLLERR == 0 => {
                    if Instant::now() >= end {
                        return Err(Error::Timeout { device: self.device.clone(), timeout });
                    }
                    continue;
                }
                Err(e) => return Err(self.err("VIDIOC_DQBUF", e)),
            }
            let index = b.index;
            let frame = if b.flags & sys::V4L2_BUF_FLAG_ERROR != 0 { None } else { Some(self.convert(&b)) };
            // give the buffer back whatever the conversion said
            let mut q = new_buffer(index);
            raw::ioctl(self.fd(), sys::VIDIOC_QBUF, &mut q).map_err(|e| self.err("VIDIOC_QBUF", e))?;
            if let Some(f) = frame {
                return f;
            }
        }
    }

    fn err(&self, ioctl: &'static str, source: io::Error) -> Error {
        Error::Ioctl { device: self.device.clone(), ioctl, source }
    }

    fn convert(&self, b: &sys::v4l2_buffer) -> Result<Frame, Error> {
        let conv_err = |why: String| Error::Convert { device: self.device.clone(), sequence: b.sequence, why };
        let map = self
            .buffers
            .get(b.index as usize)
            .ok_or_else(|| conv_err(format!("buffer index {} out of range", b.index)))?;
        if b.bytesused as usize > map.len() {
            return Err(conv_err(format!("bytesused {} > buffer length {}", b.bytesused, map.len())));
        }
        let data = map.bytes(b.bytesused as usize);
        let f = self.format;
        let (width, height, rgb) = if f.fourcc == sys::V4L2_PIX_FMT_YUYV {
            let (w, h) = (f.width as usize, f.height as usize);
            let stride = if f.bytesperline == 0 { 2 * w } else { f.bytesperline as usize };
            let mut rgb = vec![0u8; w * h * 3];
            convert::yuyv_to_rgb(data, w, h, stride, &mut rgb).map_err(conv_err)?;
            (f.width, f.height, rgb)
        } else {
            convert::jpeg_to_rgb(data).map_err(conv_err)?
        };
        let ts = b.timestamp;
        Ok(Frame {
            width,
            height,
            rgb,
            timestamp: Duration::new(ts.tv_sec.max(0) as u64, (ts.tv_usec.clamp(0, 999_999) * 1000) as u32),
            monotonic: b.flags & sys::V4L2_BUF_FLAG_TIMESTAMP_MASK == sys::V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC,
            sequence: b.sequence,
        })
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        if self.streaming {
            let mut ty = BUF_TYPE as std::ffi::c_int;
            let _ = raw::ioctl(self.fd(), sys::VIDIOC_STREAMOFF, &mut ty);
        }
        // then `buffers` (munmap) and `file` (close) drop in field order
    }
}

fn new_buffer(index: u32) -> sys::v4l2_buffer {
    let mut b: sys::v4l2_buffer = raw::zeroed();
    b.index = index;
    b.type_ = BUF_TYPE;
    b.memory = sys::V4L2_MEMORY_MMAP;
    b
}

fn enum_formats(fd: BorrowedFd<'_>) -> io::Result<Vec<FormatDesc>> {
    let mut out = Vec::new();
    for index in 0..256u32 {
        let mut d: sys::v4l2_fmtdesc = raw::zeroed();
        d.index = index;
        d.type_ = BUF_TYPE;
        match raw::ioctl(fd, sys::VIDIOC_ENUM_FMT, &mut d) {
            Ok(()) => out.push(FormatDesc {
                fourcc: d.pixelformat,
                description: cstr(&d.description),
                compressed: d.flags & sys::V4L2_FMT_FLAG_COMPRESSED != 0,
            }),
            // EINVAL ends the list
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => break,
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// The authors' retry loop for any source: calls `open(attempt)` up to `attempts` times
/// (at least once), calling `on_fail(attempt, &error)` after each failure and `wait(attempt)`
/// (which sleeps as long as the caller wants) before the next attempt. Returns the value and
/// the attempt that gave it, or the last error.
pub fn retry<T, E>(
    attempts: u32,
    mut wait: impl FnMut(u32),
    mut open: impl FnMut(u32) -> Result<T, E>,
    mut on_fail: impl FnMut(u32, &E),
) -> Result<(T, u32), E> {
    let attempts = attempts.max(1);
    let mut attempt = 1;
    loop {
        match open(attempt) {
            Ok(v) => return Ok((v, attempt)),
            Err(e) => {
                on_fail(attempt, &e);
                if attempt == attempts {
                    return Err(e);
                }
            }
        }
        wait(attempt);
        attempt += 1;
    }
}

/// Opens `device` up to `attempts` times, `interval` apart (the authors' camera node: 10 at
/// start, 5 after a drop), calling `on_fail(attempt, &error)` after each failure. Returns the
/// camera and the attempt that succeeded, or the last error. [`retry`] with [`Camera::open`].
pub fn open_with_retries(
    device: impl AsRef<Path>,
    cfg: &Config,
    attempts: u32,
    interval: Duration,
    on_fail: impl FnMut(u32, &Error),
) -> Result<(Camera, u32), Error> {
    retry(attempts, |_| std::thread::sleep(interval), |_| Camera::open(device.as_ref(), cfg), on_fail)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_specs() {
        assert_eq!(device_path("0").unwrap(), Path::new("/dev/video0"));
        assert_eq!(device_path(" 12 ").unwrap(), Path::new("/dev/video12"));
        assert_eq!(device_path("/dev/video3").unwrap(), Path::new("/dev/video3"));
        assert!(matches!(device_path(""), Err(Error::BadSpec { .. })));
        assert!(matches!(device_path("99999999999"), Err(Error::BadSpec { .. })));
    }

    #[test]
    fn fourcc_text() {
        assert_eq!(fourcc_str(sys::V4L2_PIX_FMT_YUYV), "YUYV");
        assert_eq!(fourcc_str(sys::V4L2_PIX_FMT_MJPEG), "MJPG");
        assert_eq!(fourcc_str(0x0100_0000), "0x01000000");
        assert_eq!(sys::V4L2_PIX_FMT_YUYV, 0x5659_5559);
    }

    #[test]
    fn request_numbers_by_hand() {
        // _IOR('V', 0, 104 bytes): dir 2 << 30 | 104 << 16 | 'V' << 8 | 0
        assert_eq!(sys::VIDIOC_QUERYCAP, 0x8068_5600);
        assert_eq!(sys::ioc_size(sys::VIDIOC_S_FMT), 208);
        assert_eq!(sys::VIDIOC_STREAMON, 0x4004_5612);
    }

    #[test]
    fn negotiated_fps() {
        let mut n = Negotiated {
            width: 640,
            height: 480,
            fourcc: sys::V4L2_PIX_FMT_YUYV,
            bytesperline: 1280,
            sizeimage: 614400,
            time_per_frame: Some((1, 30)),
        };
        assert_eq!(n.fps(), Some(30.0));
        assert!(n.to_string().contains("640x480 YUYV") && n.to_string().contains("30.00 fps"), "{n}");
        n.time_per_frame = Some((0, 0));
        assert_eq!(n.fps(), None);
    }

    #[test]
    fn retry_tries_until_one_works_or_the_attempts_run_out() {
        let mut fails = Vec::new();
        let mut pauses = Vec::new();
        let r = retry(5, |n| pauses.push(n), |n| if n < 3 { Err(n) } else { Ok("open") }, |n, e| fails.push((n, *e)));
        assert_eq!(r, Ok(("open", 3)));
        assert_eq!(fails, vec![(1, 1), (2, 2)]);
        assert_eq!(pauses, vec![1, 2], "a pause after each failure but the last");
        let r: Result<((), u32), u32> = retry(2, |_| {}, Err, |_, _| {});
        assert_eq!(r, Err(2));
        // zero attempts still tries once
        let r: Result<((), u32), u32> = retry(0, |_| {}, Err, |_, _| {});
        assert_eq!(r, Err(1));
    }
}

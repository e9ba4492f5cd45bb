//! The SITL camera stream: raw RGB frames over TCP, one framing shared by `cavepi sitl` (the
//! server) and `cavepi run` (the client).
//!
//! Each frame is a 16-byte header followed by the pixels, all little-endian:
//!
//! | bytes | field | |
//! |---|---|---|
//! | 0..4 | magic | `b"CPF1"` (CavePI frame, version 1) |
//! | 4..6 | width, px | u16, 1..=4096 |
//! | 6..8 | height, px | u16, 1..=4096 |
//! | 8..16 | capture time, us | u64, the twin's clock |
//! | 16.. | pixels | `width * height * 3` bytes, RGB, row-major, top row first |
//!
//! The server sends every frame to every connected client and drops a client whose write
//! fails or blocks for more than a second; a client reads frames back to back.

use anyhow::{bail, Context, Result};
use cavepi_core::messages::RgbImage;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The magic that starts every frame.
pub const MAGIC: [u8; 4] = *b"CPF1";
/// Header length, bytes.
pub const HEADER_LEN: usize = 16;
/// Largest side accepted, px.
pub const MAX_SIDE_PX: u32 = 4096;

/// A frame's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameHeader {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Capture time, us.
    pub t_us: u64,
}

impl FrameHeader {
    /// The 16 header bytes.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[0..4].copy_from_slice(&MAGIC);
        b[4..6].copy_from_slice(&(self.width as u16).to_le_bytes());
        b[6..8].copy_from_slice(&(self.height as u16).to_le_bytes());
        b[8..16].copy_from_slice(&self.t_us.to_le_bytes());
        b
    }

    /// Parses and checks 16 header bytes.
    pub fn decode(b: &[u8; HEADER_LEN]) -> Result<Self> {
        if b[0..4] != MAGIC {
            bail!("camera stream: bad magic {:02x?} (expected {:02x?} \"CPF1\")", &b[0..4], MAGIC);
        }
        let width = u16::from_le_bytes([b[4], b[5]]) as u32;
        let height = u16::from_le_bytes([b[6], b[7]]) as u32;
        if width == 0 || height == 0 || width > MAX_SIDE_PX || height > MAX_SIDE_PX {
            bail!("camera stream: frame size {width}x{height} outside 1..={MAX_SIDE_PX} px");
        }
        let t_us = u64::from_le_bytes(b[8..16].try_into().expect("8 bytes"));
        Ok(Self { width, height, t_us })
    }
}

/// Writes one frame.
pub fn write_frame(w: &mut impl Write, t_us: u64, img: &RgbImage) -> io::Result<()> {
    if img.width == 0 || img.height == 0 || img.width > MAX_SIDE_PX || img.height > MAX_SIDE_PX {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("frame {}x{}", img.width, img.height)));
    }
    if img.data.len() != img.width as usize * img.height as usize * 3 {
        return Err(io::Error::new(io::ErrorKind::InvalidInput, "frame data does not match its size"));
    }
    let h = FrameHeader { width: img.width, height: img.height, t_us };
    w.write_all(&h.encode())?;
    w.write_all(&img.data)?;
    w.flush()
}

/// Reads one frame; `Ok(None)` at a clean end of stream (between frames).
pub fn read_frame(r: &mut impl Read) -> Result<Option<(FrameHeader, RgbImage)>> {
    let mut hb = [0u8; HEADER_LEN];
    let mut got = 0;
    while got < HEADER_LEN {
        match r.read(&mut hb[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => bail!("camera stream: ended inside a header ({got} of {HEADER_LEN} bytes)"),
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e).context("camera stream: reading a header"),
        }
    }
    let h = FrameHeader::decode(&hb)?;
    let mut img = RgbImage::new(h.width, h.height);
    r.read_exact(&mut img.data).with_context(|| format!("camera stream: reading a {}x{} frame", h.width, h.height))?;
    Ok(Some((h, img)))
}

/// The server side: accepts clients on a thread and sends frames to all of them.
pub struct CameraServer {
    local: SocketAddr,
    clients: Arc<Mutex<Vec<TcpStream>>>,
    accept: Option<std::thread::JoinHandle<()>>,
}

impl CameraServer {
    /// Binds `addr` and accepts clients until `stop` is set.
    pub fn bind(addr: impl ToSocketAddrs, stop: Arc<AtomicBool>) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let local = listener.local_addr()?;
        let clients: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        let list = clients.clone();
        let accept = std::thread::Builder::new().name("camera-accept".into()).spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((s, _)) => {
                        let ok = s.set_nonblocking(false).is_ok()
                            && s.set_write_timeout(Some(Duration::from_secs(1))).is_ok()
                            && s.set_nodelay(true).is_ok();
                        if ok {
                            list.lock().unwrap_or_else(|p| p.into_inner()).push(s);
                        }
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        })?;
        Ok(Self { local, clients, accept: Some(accept) })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Connected clients.
    pub fn clients(&self) -> usize {
        self.clients.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    /// Sends a frame to every client (dropping those that fail); returns how many got it.
    pub fn broadcast(&self, t_us: u64, img: &RgbImage) -> usize {
        let mut bytes = Vec::with_capacity(HEADER_LEN + img.data.len());
        if write_frame(&mut bytes, t_us, img).is_err() {
            return 0;
        }
        let mut list = self.clients.lock().unwrap_or_else(|p| p.into_inner());
        list.retain_mut(|s| s.write_all(&bytes).is_ok());
        list.len()
    }
}

impl Drop for CameraServer {
    fn drop(&mut self) {
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut img = RgbImage::new(5, 3);
        for (i, b) in img.data.iter_mut().enumerate() {
            *b = i as u8;
        }
        let mut buf = Vec::new();
        write_frame(&mut buf, 1_234_567, &img).unwrap();
        write_frame(&mut buf, 7, &img).unwrap();
        assert_eq!(buf.len(), 2 * (HEADER_LEN + 45));
        assert_eq!(&buf[..4], b"CPF1");
        let mut r = &buf[..];
        let (h, got) = read_frame(&mut r).unwrap().unwrap();
        assert_eq!(h, FrameHeader { width: 5, height: 3, t_us: 1_234_567 });
        assert_eq!(got.data, img.data);
        assert_eq!(read_frame(&mut r).unwrap().unwrap().0.t_us, 7);
        assert!(read_frame(&mut r).unwrap().is_none());
        // truncated, bad magic, bad size
        let e = read_frame(&mut &buf[..10]).unwrap_err().to_string();
        assert!(e.contains("inside a header"), "{e}");
        let e = format!("{:#}", read_frame(&mut &buf[..30]).unwrap_err());
        assert!(e.contains("5x3"), "{e}");
        let mut bad = buf.clone();
        bad[0] = b'X';
        assert!(read_frame(&mut &bad[..]).unwrap_err().to_string().contains("magic"));
        let mut bad = buf.clone();
        bad[4] = 0;
        bad[5] = 0;
        assert!(read_frame(&mut &bad[..]).unwrap_err().to_string().contains("size"));
    }

    #[test]
    fn server_sends_to_a_client() {
        let stop = Arc::new(AtomicBool::new(false));
        let server = CameraServer::bind("127.0.0.1:0", stop.clone()).unwrap();
        let mut c = TcpStream::connect(server.local_addr()).unwrap();
        let t0 = std::time::Instant::now();
        while server.clients() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(5), "client never accepted");
            std::thread::sleep(Duration::from_millis(5));
        }
        let img = RgbImage::new(4, 4);
        assert_eq!(server.broadcast(42, &img), 1);
        let (h, _) = read_frame(&mut c).unwrap().unwrap();
        assert_eq!(h.t_us, 42);
        stop.store(true, Ordering::Relaxed);
    }
}

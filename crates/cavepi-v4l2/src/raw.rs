//! The crate's only `unsafe` code: `ioctl`, `mmap` / `munmap`, `poll`, zeroed structs and the
//! union reads. Everything above this module is safe Rust.

use crate::sys::{self, v4l2_buffer, v4l2_captureparm, v4l2_format, v4l2_pix_format, v4l2_streamparm};
use std::ffi::c_ulong;
use std::io;
use std::os::fd::{AsRawFd, BorrowedFd};

/// A V4L2 struct for which all-zero bytes are a valid value (integers, byte arrays, unions of
/// those and of raw pointers, which may be null).
///
/// # Safety
/// Implement only for `#[repr(C)]` plain-data types with no references, `NonNull`, enums or
/// other types with invalid bit patterns.
pub(crate) unsafe trait Zeroable: Copy {}
// SAFETY: each is a repr(C) struct of integers, integer arrays and unions of integers, arrays
// and raw pointers (null is valid), as in sys.rs.
unsafe impl Zeroable for sys::v4l2_capability {}
// SAFETY: as above.
unsafe impl Zeroable for sys::v4l2_fmtdesc {}
// SAFETY: as above.
unsafe impl Zeroable for sys::v4l2_format {}
// SAFETY: as above.
unsafe impl Zeroable for sys::v4l2_streamparm {}
// SAFETY: as above.
unsafe impl Zeroable for sys::v4l2_requestbuffers {}
// SAFETY: as above.
unsafe impl Zeroable for sys::v4l2_buffer {}
// SAFETY: a C int.
unsafe impl Zeroable for std::ffi::c_int {}

/// An all-zero `T`, as C code gets from `memset(&x, 0, sizeof x)`.
pub(crate) fn zeroed<T: Zeroable>() -> T {
    // SAFETY: `Zeroable` promises that all-zero bytes are a valid `T`.
    unsafe { std::mem::zeroed() }
}

/// `ioctl(fd, req, arg)`, retried on EINTR.
///
/// Panics if `req` does not encode `size_of::<T>()` as its argument size, so the kernel can
/// never read or write past `arg` (every request of `sys` is built with `_IOR/_IOW/_IOWR` over
/// the very type it is used with).
pub(crate) fn ioctl<T: Zeroable>(fd: BorrowedFd<'_>, req: c_ulong, arg: &mut T) -> io::Result<()> {
    assert_eq!(sys::ioc_size(req), size_of::<T>(), "ioctl {req:#x}: argument size mismatch");
    loop {
        // SAFETY: `fd` is an open descriptor borrowed for the call; `arg` is an exclusive,
        // properly aligned `T` of exactly the size the request encodes (checked above), so the
        // kernel's copy_from_user / copy_to_user stays inside it. `T` is plain data, so any
        // bytes the kernel writes are a valid `T`.
        let r = unsafe { libc::ioctl(fd.as_raw_fd(), req as _, arg as *mut T) };
        if r != -1 {
            return Ok(());
        }
        let e = io::Error::last_os_error();
        if e.kind() != io::ErrorKind::Interrupted {
            return Err(e);
        }
    }
}

/// `poll` for input: `Ok(None)` on timeout, else the returned events (`libc::POLLIN`, ...).
pub(crate) fn poll_in(fd: BorrowedFd<'_>, timeout_ms: i32) -> io::Result<Option<i16>> {
    let mut p = libc::pollfd { fd: fd.as_raw_fd(), events: libc::POLLIN, revents: 0 };
    loop {
        // SAFETY: `p` is one valid pollfd and nfds is 1; `fd` is open for the call.
        let r = unsafe { libc::poll(&mut p, 1, timeout_ms) };
        match r {
            0 => return Ok(None),
            n if n > 0 => return Ok(Some(p.revents)),
            _ => {
                let e = io::Error::last_os_error();
                if e.kind() != io::ErrorKind::Interrupted {
                    return Err(e);
                }
            }
        }
    }
}

/// A read-only shared mapping of one driver buffer; unmapped on drop.
pub(crate) struct Mmap {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is owned by this value alone (no aliases are handed out beyond borrows of
// `self`), and reading mapped memory from another thread is fine.
unsafe impl Send for Mmap {}

impl Mmap {
    /// Maps `len` bytes of the device at `offset` (`v4l2_buffer.m.offset` from QUERYBUF).
    pub(crate) fn new(fd: BorrowedFd<'_>, len: usize, offset: u32) -> io::Result<Self> {
        if len == 0 {
            return Err(io::Error::new(io::ErrorKind::InvalidData, "the driver reported a 0-byte buffer"));
        }
        // SAFETY: a fresh mapping chosen by the kernel (addr NULL), so it aliases no Rust memory;
        // the result is checked against MAP_FAILED before use.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                offset as libc::off_t,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        Ok(Self { ptr, len })
    }

    /// Length, bytes.
    pub(crate) fn len(&self) -> usize {
        self.len
    }

    /// The first `n` bytes (at most the mapping's length).
    ///
    /// The driver writes into a buffer only while it is queued; the caller reads it between
    /// DQBUF and the next QBUF, as the V4L2 streaming protocol requires.
    pub(crate) fn bytes(&self, n: usize) -> &[u8] {
        // SAFETY: `ptr` is a live PROT_READ mapping of `len` bytes (unmapped only in drop, which
        // needs `&mut self`); `n` is clamped to `len`; u8 has no invalid values.
        unsafe { std::slice::from_raw_parts(self.ptr as *const u8, n.min(self.len)) }
    }
}

impl Drop for Mmap {
    fn drop(&mut self) {
        // SAFETY: `ptr`/`len` are exactly what mmap returned; no borrow of the mapping outlives
        // `self` (`bytes` borrows `self`).
        unsafe {
            libc::munmap(self.ptr, self.len);
        }
    }
}

/// `fmt.pix` of a capture format.
pub(crate) fn pix(f: &v4l2_format) -> v4l2_pix_format {
    // SAFETY: every bit pattern is a valid v4l2_pix_format (all u32), and the union is at least
    // as large as it, so reading this member is always defined.
    unsafe { f.fmt.pix }
}

/// Sets `fmt.pix`.
pub(crate) fn set_pix(f: &mut v4l2_format, p: v4l2_pix_format) {
    f.fmt.pix = p; // a safe write (Copy union field)
}

/// `parm.capture` of a stream parameter block.
pub(crate) fn capture(p: &v4l2_streamparm) -> v4l2_captureparm {
    // SAFETY: all-u32 member, valid for any bits, within the union.
    unsafe { p.parm.capture }
}

/// `m.offset` of an MMAP buffer.
pub(crate) fn buf_offset(b: &v4l2_buffer) -> u32 {
    // SAFETY: a u32 at the union's start: valid for any bits (the union is fully initialised,
    // either zeroed or written by the kernel).
    unsafe { b.m.offset }
}

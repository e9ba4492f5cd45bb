//! The V4L2 structs and ioctl numbers this crate uses, written by hand from
//! `<linux/videodev2.h>` for 64-bit Linux (x86_64, aarch64; both use the asm-generic ioctl
//! encoding and LP64). `tests/layout_peer.rs` compiles a C program against the system header and
//! checks every size, offset and request number below against it.
//!
//! Only data lives here; reading a union field is in [`crate::raw`], the crate's one `unsafe`
//! module.

#![allow(non_camel_case_types)]

use std::ffi::{c_int, c_ulong, c_void};

// --- ioctl request encoding (include/uapi/asm-generic/ioctl.h) ---

/// Bits of the command number.
pub const IOC_NRBITS: u32 = 8;
/// Bits of the type ("magic") byte.
pub const IOC_TYPEBITS: u32 = 8;
/// Bits of the argument size.
pub const IOC_SIZEBITS: u32 = 14;
/// Shift of the number.
pub const IOC_NRSHIFT: u32 = 0;
/// Shift of the type.
pub const IOC_TYPESHIFT: u32 = IOC_NRSHIFT + IOC_NRBITS;
/// Shift of the size.
pub const IOC_SIZESHIFT: u32 = IOC_TYPESHIFT + IOC_TYPEBITS;
/// Shift of the direction.
pub const IOC_DIRSHIFT: u32 = IOC_SIZESHIFT + IOC_SIZEBITS;
/// Userspace writes (the kernel reads the argument).
pub const IOC_WRITE: u32 = 1;
/// Userspace reads (the kernel writes the argument).
pub const IOC_READ: u32 = 2;

/// `_IOC(dir, type, nr, size)`.
pub const fn ioc(dir: u32, ty: u8, nr: u8, size: usize) -> c_ulong {
    assert!(size < (1 << IOC_SIZEBITS), "ioctl argument too large for the encoding");
    ((dir << IOC_DIRSHIFT)
        | ((ty as u32) << IOC_TYPESHIFT)
        | ((nr as u32) << IOC_NRSHIFT)
        | ((size as u32) << IOC_SIZESHIFT)) as c_ulong
}
/// `_IOR(type, nr, T)`.
pub const fn ior<T>(ty: u8, nr: u8) -> c_ulong {
    ioc(IOC_READ, ty, nr, size_of::<T>())
}
/// `_IOW(type, nr, T)`.
pub const fn iow<T>(ty: u8, nr: u8) -> c_ulong {
    ioc(IOC_WRITE, ty, nr, size_of::<T>())
}
/// `_IOWR(type, nr, T)`.
pub const fn iowr<T>(ty: u8, nr: u8) -> c_ulong {
    ioc(IOC_READ | IOC_WRITE, ty, nr, size_of::<T>())
}
/// The argument size encoded in a request (`_IOC_SIZE`).
pub const fn ioc_size(req: c_ulong) -> usize {
    ((req as u32 >> IOC_SIZESHIFT) & ((1 << IOC_SIZEBITS) - 1)) as usize
}

/// `VIDIOC_QUERYCAP`: `_IOR('V', 0, struct v4l2_capability)`.
pub const VIDIOC_QUERYCAP: c_ulong = ior::<v4l2_capability>(b'V', 0);
/// `VIDIOC_ENUM_FMT`: `_IOWR('V', 2, struct v4l2_fmtdesc)`.
pub const VIDIOC_ENUM_FMT: c_ulong = iowr::<v4l2_fmtdesc>(b'V', 2);
/// `VIDIOC_G_FMT`: `_IOWR('V', 4, struct v4l2_format)`.
pub const VIDIOC_G_FMT: c_ulong = iowr::<v4l2_format>(b'V', 4);
/// `VIDIOC_S_FMT`: `_IOWR('V', 5, struct v4l2_format)`.
pub const VIDIOC_S_FMT: c_ulong = iowr::<v4l2_format>(b'V', 5);
/// `VIDIOC_REQBUFS`: `_IOWR('V', 8, struct v4l2_requestbuffers)`.
pub const VIDIOC_REQBUFS: c_ulong = iowr::<v4l2_requestbuffers>(b'V', 8);
/// `VIDIOC_QUERYBUF`: `_IOWR('V', 9, struct v4l2_buffer)`.
pub const VIDIOC_QUERYBUF: c_ulong = iowr::<v4l2_buffer>(b'V', 9);
/// `VIDIOC_QBUF`: `_IOWR('V', 15, struct v4l2_buffer)`.
pub const VIDIOC_QBUF: c_ulong = iowr::<v4l2_buffer>(b'V', 15);
/// `VIDIOC_DQBUF`: `_IOWR('V', 17, struct v4l2_buffer)`.
pub const VIDIOC_DQBUF: c_ulong = iowr::<v4l2_buffer>(b'V', 17);
/// `VIDIOC_STREAMON`: `_IOW('V', 18, int)`.
pub const VIDIOC_STREAMON: c_ulong = iow::<c_int>(b'V', 18);
/// `VIDIOC_STREAMOFF`: `_IOW('V', 19, int)`.
pub const VIDIOC_STREAMOFF: c_ulong = iow::<c_int>(b'V', 19);
/// `VIDIOC_G_PARM`: `_IOWR('V', 21, struct v4l2_streamparm)`.
pub const VIDIOC_G_PARM: c_ulong = iowr::<v4l2_streamparm>(b'V', 21);
/// `VIDIOC_S_PARM`: `_IOWR('V', 22, struct v4l2_streamparm)`.
pub const VIDIOC_S_PARM: c_ulong = iowr::<v4l2_streamparm>(b'V', 22);

// --- constants ---

/// `V4L2_CAP_VIDEO_CAPTURE`.
pub const V4L2_CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
/// `V4L2_CAP_STREAMING`.
pub const V4L2_CAP_STREAMING: u32 = 0x0400_0000;
/// `V4L2_CAP_DEVICE_CAPS`: `device_caps` is filled in.
pub const V4L2_CAP_DEVICE_CAPS: u32 = 0x8000_0000;
/// `V4L2_BUF_TYPE_VIDEO_CAPTURE`.
pub const V4L2_BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
/// `V4L2_MEMORY_MMAP`.
pub const V4L2_MEMORY_MMAP: u32 = 1;
/// `V4L2_FIELD_ANY`.
pub const V4L2_FIELD_ANY: u32 = 0;
/// `V4L2_FIELD_NONE` (progressive).
pub const V4L2_FIELD_NONE: u32 = 1;
/// `V4L2_CAP_TIMEPERFRAME` (in `v4l2_captureparm.capability`).
pub const V4L2_CAP_TIMEPERFRAME: u32 = 0x1000;
/// `V4L2_FMT_FLAG_COMPRESSED`.
pub const V4L2_FMT_FLAG_COMPRESSED: u32 = 0x0001;
/// `V4L2_BUF_FLAG_ERROR`: the buffer's data may be corrupt.
pub const V4L2_BUF_FLAG_ERROR: u32 = 0x0000_0040;
/// `V4L2_BUF_FLAG_TIMESTAMP_MASK`.
pub const V4L2_BUF_FLAG_TIMESTAMP_MASK: u32 = 0x0000_e000;
/// `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`: the timestamp is `CLOCK_MONOTONIC`.
pub const V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x0000_2000;

/// `v4l2_fourcc(a, b, c, d)`.
pub const fn fourcc(code: &[u8; 4]) -> u32 {
    u32::from_le_bytes(*code)
}
/// `V4L2_PIX_FMT_YUYV`: packed 4:2:2, Y0 U Y1 V.
pub const V4L2_PIX_FMT_YUYV: u32 = fourcc(b"YUYV");
/// `V4L2_PIX_FMT_MJPEG`: Motion-JPEG.
pub const V4L2_PIX_FMT_MJPEG: u32 = fourcc(b"MJPG");
/// `V4L2_PIX_FMT_JPEG`: JFIF JPEG.
pub const V4L2_PIX_FMT_JPEG: u32 = fourcc(b"JPEG");

// --- structs ---

/// `struct v4l2_capability` (104 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct v4l2_capability {
    pub driver: [u8; 16],
    pub card: [u8; 32],
    pub bus_info: [u8; 32],
    pub version: u32,
    pub capabilities: u32,
    pub device_caps: u32,
    pub reserved: [u32; 3],
}

/// `struct v4l2_fmtdesc` (64 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct v4l2_fmtdesc {
    pub index: u32,
    pub type_: u32,
    pub flags: u32,
    pub description: [u8; 32],
    pub pixelformat: u32,
    pub mbus_code: u32,
    pub reserved: [u32; 3],
}

/// `struct v4l2_pix_format` (48 bytes; `ycbcr_enc` is a union of two `__u32`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct v4l2_pix_format {
    pub width: u32,
    pub height: u32,
    pub pixelformat: u32,
    pub field: u32,
    pub bytesperline: u32,
    pub sizeimage: u32,
    pub colorspace: u32,
    pub priv_: u32,
    pub flags: u32,
    pub ycbcr_enc: u32,
    pub quantization: u32,
    pub xfer_func: u32,
}

/// The `fmt` union of `struct v4l2_format`: 200 bytes, but pointer-aligned, because its
/// `struct v4l2_window` member holds pointers (`clips`, `bitmap`). So `fmt` starts at offset 8,
/// not 4, and the struct is 208 bytes on 64-bit; a 4-aligned union would give 204 and a
/// different `VIDIOC_S_FMT` number.
#[repr(C)]
#[derive(Clone, Copy)]
pub union v4l2_format_fmt {
    pub pix: v4l2_pix_format,
    pub raw_data: [u8; 200],
    /// Alignment only (the pointers of `v4l2_window`); zero-sized.
    pub _align: [*mut c_void; 0],
}

/// `struct v4l2_format` (208 bytes on 64-bit).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct v4l2_format {
    pub type_: u32,
    pub fmt: v4l2_format_fmt,
}

/// `struct v4l2_fract`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct v4l2_fract {
    pub numerator: u32,
    pub denominator: u32,
}

/// `struct v4l2_captureparm` (40 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct v4l2_captureparm {
    pub capability: u32,
    pub capturemode: u32,
    pub timeperframe: v4l2_fract,
    pub extendedmode: u32,
    pub readbuffers: u32,
    pub reserved: [u32; 4],
}

/// The `parm` union of `struct v4l2_streamparm`: 200 bytes, 4-aligned (only `__u32`s inside).
#[repr(C)]
#[derive(Clone, Copy)]
pub union v4l2_streamparm_parm {
    pub capture: v4l2_captureparm,
    pub raw_data: [u8; 200],
}

/// `struct v4l2_streamparm` (204 bytes).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct v4l2_streamparm {
    pub type_: u32,
    pub parm: v4l2_streamparm_parm,
}

/// `struct v4l2_requestbuffers` (20 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct v4l2_requestbuffers {
    pub count: u32,
    pub type_: u32,
    pub memory: u32,
    pub capabilities: u32,
    pub flags: u8,
    pub reserved: [u8; 3],
}

/// `struct timeval` as the uapi header sees it on 64-bit Linux (`long tv_sec, tv_usec`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct timeval {
    pub tv_sec: i64,
    pub tv_usec: i64,
}

/// `struct v4l2_timecode` (16 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct v4l2_timecode {
    pub type_: u32,
    pub flags: u32,
    pub frames: u8,
    pub seconds: u8,
    pub minutes: u8,
    pub hours: u8,
    pub userbits: [u8; 4],
}

/// The `m` union of `struct v4l2_buffer` (8 bytes, 8-aligned: `unsigned long`, a pointer).
#[repr(C)]
#[derive(Clone, Copy)]
pub union v4l2_buffer_m {
    pub offset: u32,
    pub userptr: c_ulong,
    pub planes: *mut c_void,
    pub fd: i32,
}

/// `struct v4l2_buffer` (88 bytes on 64-bit: 4 bytes of padding before the 8-aligned
/// `timestamp` at 24, `m` at 64).
#[repr(C)]
#[derive(Clone, Copy)]
pub struct v4l2_buffer {
    pub index: u32,
    pub type_: u32,
    pub bytesused: u32,
    pub flags: u32,
    pub field: u32,
    pub timestamp: timeval,
    pub timecode: v4l2_timecode,
    pub sequence: u32,
    pub memory: u32,
    pub m: v4l2_buffer_m,
    pub length: u32,
    pub reserved2: u32,
    /// `union { __s32 request_fd; __u32 reserved; }`.
    pub request_fd: i32,
}

#[cfg(not(all(target_os = "linux", target_pointer_width = "64")))]
compile_error!("cavepi-v4l2's struct layouts are written for 64-bit Linux (x86_64, aarch64)");

// The sizes and request numbers `tests/layout_peer.rs` measured from the C header on x86_64,
// asserted at compile time, so a build for aarch64 (`cargo check --target
// aarch64-unknown-linux-gnu`) proves the Rust layouts are the same there too.
const _: () = {
    assert!(size_of::<v4l2_capability>() == 104);
    assert!(size_of::<v4l2_fmtdesc>() == 64);
    assert!(size_of::<v4l2_pix_format>() == 48);
    assert!(size_of::<v4l2_format>() == 208 && align_of::<v4l2_format>() == 8);
    assert!(std::mem::offset_of!(v4l2_format, fmt) == 8);
    assert!(size_of::<v4l2_streamparm>() == 204);
    assert!(size_of::<v4l2_requestbuffers>() == 20);
    assert!(size_of::<v4l2_buffer>() == 88 && std::mem::offset_of!(v4l2_buffer, m) == 64);
    assert!(std::mem::offset_of!(v4l2_buffer, timestamp) == 24);
    assert!(VIDIOC_QUERYCAP == 0x8068_5600);
    assert!(VIDIOC_S_FMT == 0xc0d0_5605);
    assert!(VIDIOC_QBUF == 0xc058_560f && VIDIOC_DQBUF == 0xc058_5611);
    assert!(VIDIOC_S_PARM == 0xc0cc_5616);
    assert!(VIDIOC_REQBUFS == 0xc014_5608);
};

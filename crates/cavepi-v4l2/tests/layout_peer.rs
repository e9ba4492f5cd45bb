//! Layout peer: a C program compiled with `cc` against the system's `<linux/videodev2.h>` prints
//! the size and alignment of every struct this crate binds, the offset of every field it uses,
//! the ioctl request numbers and the constants; each must equal the hand-written Rust value.
//!
//! No `cc` or no header is a failure with the reason (Debian: `apt-get install gcc
//! linux-libc-dev`), never a skip.

use cavepi_v4l2::sys::*;
use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};
use std::process::Command;

/// (C expression printed as unsigned long, Rust value).
fn rust_values() -> Vec<(String, u64)> {
    let mut v: Vec<(String, u64)> = Vec::new();
    macro_rules! size {
        ($c:literal, $r:ty) => {
            v.push((format!("sizeof(struct {})", $c), size_of::<$r>() as u64));
            v.push((format!("_Alignof(struct {})", $c), align_of::<$r>() as u64));
        };
    }
    macro_rules! off {
        ($c:literal, $r:ty, $cf:literal, $($rf:tt)+) => {
            v.push((format!("offsetof(struct {}, {})", $c, $cf), offset_of!($r, $($rf)+) as u64));
        };
    }
    macro_rules! konst {
        ($($name:ident),+) => {
            $(v.push((stringify!($name).to_string(), $name as u64));)+
        };
    }
    size!("v4l2_capability", v4l2_capability);
    off!("v4l2_capability", v4l2_capability, "driver", driver);
    off!("v4l2_capability", v4l2_capability, "card", card);
    off!("v4l2_capability", v4l2_capability, "bus_info", bus_info);
    off!("v4l2_capability", v4l2_capability, "version", version);
    off!("v4l2_capability", v4l2_capability, "capabilities", capabilities);
    off!("v4l2_capability", v4l2_capability, "device_caps", device_caps);
    off!("v4l2_capability", v4l2_capability, "reserved", reserved);

    size!("v4l2_fmtdesc", v4l2_fmtdesc);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "index", index);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "type", type_);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "flags", flags);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "description", description);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "pixelformat", pixelformat);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "mbus_code", mbus_code);
    off!("v4l2_fmtdesc", v4l2_fmtdesc, "reserved", reserved);

    size!("v4l2_pix_format", v4l2_pix_format);
    off!("v4l2_pix_format", v4l2_pix_format, "width", width);
    off!("v4l2_pix_format", v4l2_pix_format, "height", height);
    off!("v4l2_pix_format", v4l2_pix_format, "pixelformat", pixelformat);
    off!("v4l2_pix_format", v4l2_pix_format, "field", field);
    off!("v4l2_pix_format", v4l2_pix_format, "bytesperline", bytesperline);
    off!("v4l2_pix_format", v4l2_pix_format, "sizeimage", sizeimage);
    off!("v4l2_pix_format", v4l2_pix_format, "colorspace", colorspace);
    off!("v4l2_pix_format", v4l2_pix_format, "priv", priv_);
    off!("v4l2_pix_format", v4l2_pix_format, "flags", flags);
    off!("v4l2_pix_format", v4l2_pix_format, "ycbcr_enc", ycbcr_enc);
    off!("v4l2_pix_format", v4l2_pix_format, "quantization", quantization);
    off!("v4l2_pix_format", v4l2_pix_format, "xfer_func", xfer_func);

    size!("v4l2_format", v4l2_format);
    off!("v4l2_format", v4l2_format, "type", type_);
    off!("v4l2_format", v4l2_format, "fmt", fmt);
    off!("v4l2_format", v4l2_format, "fmt.pix", fmt.pix);
    off!("v4l2_format", v4l2_format, "fmt.raw_data", fmt.raw_data);
    v.push(("sizeof(((struct v4l2_format *)0)->fmt)".into(), size_of::<v4l2_format_fmt>() as u64));

    size!("v4l2_fract", v4l2_fract);
    size!("v4l2_captureparm", v4l2_captureparm);
    off!("v4l2_captureparm", v4l2_captureparm, "capability", capability);
    off!("v4l2_captureparm", v4l2_captureparm, "capturemode", capturemode);
    off!("v4l2_captureparm", v4l2_captureparm, "timeperframe", timeperframe);
    off!("v4l2_captureparm", v4l2_captureparm, "timeperframe.numerator", timeperframe.numerator);
    off!("v4l2_captureparm", v4l2_captureparm, "timeperframe.denominator", timeperframe.denominator);
    off!("v4l2_captureparm", v4l2_captureparm, "extendedmode", extendedmode);
    off!("v4l2_captureparm", v4l2_captureparm, "readbuffers", readbuffers);
    off!("v4l2_captureparm", v4l2_captureparm, "reserved", reserved);

    size!("v4l2_streamparm", v4l2_streamparm);
    off!("v4l2_streamparm", v4l2_streamparm, "type", type_);
    off!("v4l2_streamparm", v4l2_streamparm, "parm", parm);
    off!("v4l2_streamparm", v4l2_streamparm, "parm.capture", parm.capture);
    v.push(("sizeof(((struct v4l2_streamparm *)0)->parm)".into(), size_of::<v4l2_streamparm_parm>() as u64));

    size!("v4l2_requestbuffers", v4l2_requestbuffers);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "count", count);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "type", type_);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "memory", memory);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "capabilities", capabilities);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "flags", flags);
    off!("v4l2_requestbuffers", v4l2_requestbuffers, "reserved", reserved);

    size!("timeval", timeval);
    off!("timeval", timeval, "tv_sec", tv_sec);
    off!("timeval", timeval, "tv_usec", tv_usec);
    size!("v4l2_timecode", v4l2_timecode);
    off!("v4l2_timecode", v4l2_timecode, "type", type_);
    off!("v4l2_timecode", v4l2_timecode, "flags", flags);
    off!("v4l2_timecode", v4l2_timecode, "frames", frames);
    off!("v4l2_timecode", v4l2_timecode, "hours", hours);
    off!("v4l2_timecode", v4l2_timecode, "userbits", userbits);

    size!("v4l2_buffer", v4l2_buffer);
    off!("v4l2_buffer", v4l2_buffer, "index", index);
    off!("v4l2_buffer", v4l2_buffer, "type", type_);
    off!("v4l2_buffer", v4l2_buffer, "bytesused", bytesused);
    off!("v4l2_buffer", v4l2_buffer, "flags", flags);
    off!("v4l2_buffer", v4l2_buffer, "field", field);
    off!("v4l2_buffer", v4l2_buffer, "timestamp", timestamp);
    off!("v4l2_buffer", v4l2_buffer, "timestamp.tv_sec", timestamp.tv_sec);
    off!("v4l2_buffer", v4l2_buffer, "timestamp.tv_usec", timestamp.tv_usec);
    off!("v4l2_buffer", v4l2_buffer, "timecode", timecode);
    off!("v4l2_buffer", v4l2_buffer, "sequence", sequence);
    off!("v4l2_buffer", v4l2_buffer, "memory", memory);
    off!("v4l2_buffer", v4l2_buffer, "m", m);
    off!("v4l2_buffer", v4l2_buffer, "m.offset", m.offset);
    off!("v4l2_buffer", v4l2_buffer, "m.userptr", m.userptr);
    off!("v4l2_buffer", v4l2_buffer, "length", length);
    off!("v4l2_buffer", v4l2_buffer, "reserved2", reserved2);
    off!("v4l2_buffer", v4l2_buffer, "request_fd", request_fd);
    v.push(("sizeof(((struct v4l2_buffer *)0)->m)".into(), size_of::<v4l2_buffer_m>() as u64));

    konst!(
        VIDIOC_QUERYCAP,
        VIDIOC_ENUM_FMT,
        VIDIOC_G_FMT,
        VIDIOC_S_FMT,
        VIDIOC_REQBUFS,
        VIDIOC_QUERYBUF,
        VIDIOC_QBUF,
        VIDIOC_DQBUF,
        VIDIOC_STREAMON,
        VIDIOC_STREAMOFF,
        VIDIOC_G_PARM,
        VIDIOC_S_PARM,
        V4L2_CAP_VIDEO_CAPTURE,
        V4L2_CAP_STREAMING,
        V4L2_CAP_DEVICE_CAPS,
        V4L2_BUF_TYPE_VIDEO_CAPTURE,
        V4L2_MEMORY_MMAP,
        V4L2_FIELD_ANY,
        V4L2_FIELD_NONE,
        V4L2_CAP_TIMEPERFRAME,
        V4L2_FMT_FLAG_COMPRESSED,
        V4L2_BUF_FLAG_ERROR,
        V4L2_BUF_FLAG_TIMESTAMP_MASK,
        V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC,
        V4L2_PIX_FMT_YUYV,
        V4L2_PIX_FMT_MJPEG,
        V4L2_PIX_FMT_JPEG
    );
    v
}

#[test]
#[ignore = "peer: a C compiler and the kernel's videodev2.h; the test script runs it with --release -- --include-ignored"]
fn rust_layouts_match_the_system_videodev2_header() {
    let header = std::path::Path::new("/usr/include/linux/videodev2.h");
    assert!(
        header.exists(),
        "{} is missing: the layout peer needs the kernel's uapi headers (Debian: apt-get install linux-libc-dev)",
        header.display()
    );
    let vals = rust_values();
    let mut c = String::from(
        "#include <stddef.h>\n#include <stdio.h>\n#include <sys/time.h>\n#include <linux/videodev2.h>\nint main(void) {\n",
    );
    for (expr, _) in &vals {
        c.push_str(&format!("  printf(\"%s\\t%lu\\n\", \"{expr}\", (unsigned long)({expr}));\n"));
    }
    c.push_str("  return 0;\n}\n");
    let dir = cavepi_testkit::temp_dir("v4l2-layout");
    let (src, exe) = (dir.join("layout.c"), dir.join("layout"));
    std::fs::write(&src, &c).unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc).arg("-std=gnu11").arg("-o").arg(&exe).arg(&src).output().unwrap_or_else(|e| {
        panic!("cannot run the C compiler `{cc}` ({e}): the layout peer needs it (Debian: apt-get install gcc)")
    });
    assert!(out.status.success(), "{cc} failed on {}:\n{}", src.display(), String::from_utf8_lossy(&out.stderr));
    let run = Command::new(&exe).output().expect("run the layout program");
    assert!(run.status.success(), "the layout program failed: {}", String::from_utf8_lossy(&run.stderr));
    let text = String::from_utf8(run.stdout).unwrap();
    let from_c: BTreeMap<&str, u64> = text
        .lines()
        .map(|l| {
            let (k, v) = l.split_once('\t').expect("key\\tvalue");
            (k, v.parse().expect("a number"))
        })
        .collect();
    assert_eq!(from_c.len(), vals.len(), "every value printed once");
    let mut bad = Vec::new();
    for (expr, rust) in &vals {
        let c = from_c[expr.as_str()];
        if c != *rust {
            bad.push(format!("{expr}: C {c} ({c:#x}), Rust {rust} ({rust:#x})"));
        }
    }
    assert!(
        bad.is_empty(),
        "{} of {} values differ from <linux/videodev2.h>:\n{}",
        bad.len(),
        vals.len(),
        bad.join("\n")
    );
    eprintln!("{} sizes, offsets, request numbers and constants match <linux/videodev2.h>", vals.len());
    let _ = std::fs::remove_dir_all(&dir);
}

//! Error paths that need no camera: a missing device (after the retries), a regular file and
//! `/dev/null` (not V4L2 devices). No panics, the device named in every message.

use cavepi_v4l2::{open_with_retries, Camera, Config, Error};
use std::time::{Duration, Instant};

#[test]
fn a_missing_device_fails_after_every_retry() {
    let dev = "/dev/video-cavepi-missing-99";
    let mut seen = Vec::new();
    let t0 = Instant::now();
    let e = open_with_retries(dev, &Config::default(), 4, Duration::from_millis(30), |n, e| {
        seen.push((n, e.to_string()));
    })
    .unwrap_err();
    let took = t0.elapsed();
    assert_eq!(seen.iter().map(|s| s.0).collect::<Vec<_>>(), [1, 2, 3, 4]);
    assert!(took >= Duration::from_millis(90), "3 pauses of 30 ms, took {took:?}");
    assert!(matches!(&e, Error::Open { .. }), "{e:?}");
    assert_eq!(e.os_error().unwrap().kind(), std::io::ErrorKind::NotFound);
    let msg = e.to_string();
    assert!(msg.starts_with(dev) && msg.contains("cannot open") && msg.contains("No such file"), "{msg}");
    assert_eq!(seen[3].1, msg);
}

#[test]
fn a_regular_file_is_not_a_v4l2_device() {
    let dir = cavepi_testkit::temp_dir("v4l2-regular");
    let p = dir.join("video0");
    std::fs::write(&p, b"not a camera").unwrap();
    let e = Camera::open(&p, &Config::default()).unwrap_err();
    assert!(matches!(&e, Error::NotV4l2 { .. }), "{e:?}");
    assert_eq!(e.os_error().unwrap().raw_os_error(), Some(libc_enotty()), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains(&*p.to_string_lossy()) && msg.contains("not a V4L2 device") && msg.contains("VIDIOC_QUERYCAP"),
        "{msg}"
    );
    // the same through the retry loop: every attempt gives the same error
    let mut n = 0;
    let e2 = open_with_retries(&p, &Config::default(), 2, Duration::from_millis(1), |_, _| n += 1).unwrap_err();
    assert_eq!((n, e2.to_string()), (2, msg));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn dev_null_is_not_a_v4l2_device() {
    let e = Camera::open("/dev/null", &Config::default()).unwrap_err();
    assert!(matches!(&e, Error::NotV4l2 { .. }), "{e:?}");
    assert!(e.to_string().starts_with("/dev/null: not a V4L2 device"), "{e}");
}

#[test]
fn a_directory_cannot_be_opened_read_write() {
    let e = Camera::open("/", &Config::default()).unwrap_err();
    assert!(matches!(&e, Error::Open { .. }), "{e:?}");
    assert!(e.to_string().starts_with("/: cannot open"), "{e}");
}

/// ENOTTY ("Inappropriate ioctl for device"), 25 on Linux.
fn libc_enotty() -> i32 {
    25
}

//! Gamepads read from the Linux input layer directly (`/dev/input/event*`, evdev), with no C
//! library: the kernel's event records and two `ioctl`s (the device's capabilities and its axes'
//! ranges) are all a gamepad needs.
//!
//! The first device that has a gamepad's south button (`BTN_SOUTH`, A / cross) and a left
//! stick (`ABS_X`) is used; while none is present the input folder is scanned again every
//! [`RESCAN`], so a pad plugged in later is picked up, and one pulled out centres its sticks.
//! The sticks are the kernel's `ABS_X` / `ABS_Y` (left) and `ABS_RX` / `ABS_RY` (right; `ABS_Z`
//! / `ABS_RZ` on pads without them), scaled by the ranges the driver reports to [-1, 1] with
//! up and right positive (evdev's y axes grow downwards). The D-pad is either buttons
//! (`BTN_DPAD_*`) or the hat axis `ABS_HAT0Y`; both are read.

use std::fs::{File, OpenOptions};
use std::io::{ErrorKind, Read};
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// How often the input folder is scanned again while no gamepad is open.
pub(crate) const RESCAN: Duration = Duration::from_secs(2);

// input-event-codes.h
const EV_KEY: u16 = 0x01;
const EV_ABS: u16 = 0x03;
const ABS_X: u16 = 0x00;
const ABS_Y: u16 = 0x01;
const ABS_Z: u16 = 0x02;
const ABS_RX: u16 = 0x03;
const ABS_RY: u16 = 0x04;
const ABS_RZ: u16 = 0x05;
const ABS_HAT0Y: u16 = 0x11;
const ABS_COUNT: usize = 0x40;
const BTN_SOUTH: u16 = 0x130;
const BTN_NORTH: u16 = 0x133;
const BTN_SELECT: u16 = 0x13a;
const BTN_START: u16 = 0x13b;
const BTN_DPAD_UP: u16 = 0x220;
const BTN_DPAD_DOWN: u16 = 0x221;
const KEY_COUNT: usize = 0x300;

/// The gamepad's stick positions, each in [-1, 1] (up and right positive).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct PadAxes {
    pub left_x: f32,
    pub left_y: f32,
    pub right_x: f32,
    pub right_y: f32,
}

/// The range an axis reports, as the driver gives it (`struct input_absinfo`'s min and max).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AxisRange {
    pub min: i32,
    pub max: i32,
}

impl AxisRange {
    /// `raw` scaled to [-1, 1] over the range (0 at its middle); 0 for a range of no width.
    pub fn unit(self, raw: i32) -> f32 {
        let half = (self.max as f64 - self.min as f64) / 2.0;
        if half <= 0.0 {
            return 0.0;
        }
        let mid = (self.max as f64 + self.min as f64) / 2.0;
        (((raw as f64 - mid) / half) as f32).clamp(-1.0, 1.0)
    }
}

/// Which kernel axes are the sticks, and their ranges.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PadLayout {
    /// `ABS_RX` / `ABS_RY`, or `ABS_Z` / `ABS_RZ` on pads without them.
    pub right: (u16, u16),
    /// Each axis's range, indexed by its code; `None` where the device has no such axis.
    pub ranges: Vec<Option<AxisRange>>,
}

impl PadLayout {
    /// The layout of a device that has the axes `ranges` (indexed by code).
    pub fn new(ranges: Vec<Option<AxisRange>>) -> PadLayout {
        let has = |c: u16| ranges.get(c as usize).is_some_and(|r| r.is_some());
        let right = if has(ABS_RX) || !has(ABS_Z) { (ABS_RX, ABS_RY) } else { (ABS_Z, ABS_RZ) };
        PadLayout { right, ranges }
    }
}

/// The keyboard key a gamepad button (an evdev key code) stands for.
pub(crate) fn button_key(code: u16) -> Option<char> {
    Some(match code {
        BTN_START => '1',
        BTN_SELECT => '0',
        BTN_DPAD_UP => 'r',
        BTN_DPAD_DOWN => 'v',
        BTN_NORTH => 'l',
        BTN_SOUTH => 's',
        _ => return None,
    })
}

/// The pad's state, changed one kernel event at a time.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct PadState {
    pub axes: PadAxes,
    hat_y: i32,
}

impl PadState {
    /// Applies one event (`type`, `code`, `value` of a `struct input_event`); a button press
    /// (or the hat moved off centre) returns the key it stands for.
    pub fn apply(&mut self, layout: &PadLayout, ev_type: u16, code: u16, value: i32) -> Option<char> {
        match ev_type {
            // 1 = press (0 release, 2 auto-repeat)
            EV_KEY if value == 1 => button_key(code),
            EV_ABS if code == ABS_HAT0Y => {
                let was = std::mem::replace(&mut self.hat_y, value.signum());
                match (was, value.signum()) {
                    (0, -1) => Some('r'),
                    (0, 1) => Some('v'),
                    _ => None,
                }
            }
            EV_ABS => {
                let range = layout.ranges.get(code as usize).copied().flatten()?;
                let v = range.unit(value);
                if code == ABS_X {
                    self.axes.left_x = v;
                } else if code == ABS_Y {
                    self.axes.left_y = -v;
                } else if code == layout.right.0 {
                    self.axes.right_x = v;
                } else if code == layout.right.1 {
                    self.axes.right_y = -v;
                }
                None
            }
            _ => None,
        }
    }
}

/// One `struct input_event` as the kernel writes it: its type, code and value.
pub(crate) fn decode_event(rec: &[u8]) -> Option<(u16, u16, i32)> {
    if rec.len() != std::mem::size_of::<libc::input_event>() {
        return None;
    }
    // SAFETY: `rec` has exactly the size of `input_event`, a plain C struct of integers for
    // which every bit pattern is valid; read_unaligned copies it out whatever `rec`'s alignment.
    let ev: libc::input_event = unsafe { std::ptr::read_unaligned(rec.as_ptr().cast()) };
    Some((ev.type_, ev.code, ev.value))
}

// ioctl request numbers, the kernel's generic _IOC layout (x86_64, aarch64, armv7).
const fn ioc_read(nr: u32, size: usize) -> u64 {
    (2u64 << 30) | ((size as u64) << 16) | ((b'E' as u64) << 8) | nr as u64
}

/// Whether bit `i` of a kernel bit mask is set.
fn bit(mask: &[u8], i: usize) -> bool {
    mask.get(i / 8).is_some_and(|b| b & (1 << (i % 8)) != 0)
}

/// `EVIOCGBIT(ev, len)`: the codes of event type `ev` the device has.
fn caps(f: &File, ev: u32, len: usize) -> Option<Vec<u8>> {
    let mut buf = vec![0u8; len];
    // SAFETY: the request writes at most `len` bytes into `buf`, which has `len` bytes.
    let n = unsafe { libc::ioctl(f.as_raw_fd(), ioc_read(0x20 + ev, len) as _, buf.as_mut_ptr()) };
    (n >= 0).then_some(buf)
}

/// `EVIOCGABS(code)`: an axis's range.
fn abs_range(f: &File, code: u16) -> Option<AxisRange> {
    // SAFETY: input_absinfo is plain integers; zeroed is a valid value.
    let mut info: libc::input_absinfo = unsafe { std::mem::zeroed() };
    let req = ioc_read(0x40 + code as u32, std::mem::size_of::<libc::input_absinfo>());
    // SAFETY: the request writes one input_absinfo into `info`.
    let n = unsafe { libc::ioctl(f.as_raw_fd(), req as _, &mut info as *mut libc::input_absinfo) };
    (n >= 0).then_some(AxisRange { min: info.minimum, max: info.maximum })
}

/// `EVIOCGNAME`: the device's name.
fn device_name(f: &File) -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the request writes at most 256 bytes into `buf`.
    let n = unsafe { libc::ioctl(f.as_raw_fd(), ioc_read(0x06, buf.len()) as _, buf.as_mut_ptr()) };
    if n <= 0 {
        return "unnamed".into();
    }
    let s = &buf[..(n as usize).min(buf.len())];
    String::from_utf8_lossy(s.split(|&b| b == 0).next().unwrap_or(s)).into_owned()
}

/// An open gamepad device.
struct Device {
    file: File,
    layout: PadLayout,
    name: String,
}

impl Device {
    /// The device at `path` if it is a gamepad (a south button and a left stick).
    fn open(path: &Path) -> Option<Device> {
        let file = OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path).ok()?;
        let keys = caps(&file, EV_KEY as u32, KEY_COUNT / 8)?;
        let abs = caps(&file, EV_ABS as u32, ABS_COUNT / 8)?;
        if !bit(&keys, BTN_SOUTH as usize) || !bit(&abs, ABS_X as usize) {
            return None;
        }
        let ranges = (0..ABS_COUNT as u16).map(|c| if bit(&abs, c as usize) { abs_range(&file, c) } else { None });
        let layout = PadLayout::new(ranges.collect());
        Some(Device { name: device_name(&file), file, layout })
    }
}

/// The event devices in `dir`, in their kernel order (`event0`, `event1`, ..., `event10`).
fn event_devices(dir: &Path) -> Vec<PathBuf> {
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let n = e.file_name().to_str()?.strip_prefix("event")?.parse().ok()?;
            Some((n, e.path()))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, p)| p).collect()
}

/// The first gamepad's state, read from the kernel's events.
pub(crate) struct Pad {
    dir: PathBuf,
    device: Option<Device>,
    state: PadState,
    next_scan: Instant,
}

impl Pad {
    /// Watches `/dev/input` for a gamepad.
    pub fn open() -> Pad {
        let mut pad =
            Pad { dir: "/dev/input".into(), device: None, state: PadState::default(), next_scan: Instant::now() };
        pad.scan();
        if pad.device.is_none() {
            eprint!("no gamepad found in {}; keyboard only until one is plugged in\r\n", pad.dir.display());
        }
        pad
    }

    fn scan(&mut self) {
        self.next_scan = Instant::now() + RESCAN;
        self.device = event_devices(&self.dir).iter().find_map(|p| Device::open(p));
        if let Some(d) = &self.device {
            eprint!("gamepad: {}\r\n", d.name);
        }
    }

    /// The sticks' positions now.
    pub fn axes(&self) -> PadAxes {
        self.state.axes
    }

    /// Drains the waiting events: button presses as keys, stick moves into the axes.
    pub fn poll(&mut self, keys: &mut Vec<char>) {
        if self.device.is_none() && Instant::now() >= self.next_scan {
            self.scan();
        }
        let Some(dev) = self.device.as_mut() else { return };
        let mut rec = vec![0u8; std::mem::size_of::<libc::input_event>() * 64];
        loop {
            match dev.file.read(&mut rec) {
                Ok(0) => break,
                Ok(n) => {
                    let size = std::mem::size_of::<libc::input_event>();
                    for one in rec[..n - n % size].chunks_exact(size) {
                        if let Some((t, c, v)) = decode_event(one) {
                            keys.extend(self.state.apply(&dev.layout, t, c, v));
                        }
                    }
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => {
                    eprint!("gamepad {} gone ({e}); sticks centred\r\n", dev.name);
                    self.device = None;
                    self.state = PadState::default();
                    self.next_scan = Instant::now() + RESCAN;
                    break;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pad_layout() -> PadLayout {
        let mut ranges = vec![None; ABS_COUNT];
        for c in [ABS_X, ABS_Y, ABS_RX, ABS_RY] {
            ranges[c as usize] = Some(AxisRange { min: -32768, max: 32767 });
        }
        ranges[ABS_HAT0Y as usize] = Some(AxisRange { min: -1, max: 1 });
        PadLayout::new(ranges)
    }

    #[test]
    fn axes_are_scaled_by_their_range_with_up_and_right_positive() {
        let r = AxisRange { min: 0, max: 255 };
        assert_eq!(r.unit(0), -1.0);
        assert_eq!(r.unit(255), 1.0);
        assert!(r.unit(128).abs() < 0.01);
        assert_eq!(r.unit(10_000), 1.0, "clamped");
        assert_eq!(AxisRange { min: 5, max: 5 }.unit(5), 0.0);

        let l = pad_layout();
        let mut s = PadState::default();
        assert_eq!(s.apply(&l, EV_ABS, ABS_Y, -32768), None);
        assert_eq!(s.apply(&l, EV_ABS, ABS_X, 32767), None);
        assert_eq!(s.apply(&l, EV_ABS, ABS_RY, 32767), None);
        assert_eq!(s.apply(&l, EV_ABS, ABS_RX, 0), None);
        // stick up is evdev's minimum; up is positive here
        assert_eq!(s.axes.left_y, 1.0);
        assert_eq!(s.axes.left_x, 1.0);
        assert_eq!(s.axes.right_y, -1.0);
        assert!(s.axes.right_x.abs() < 1e-4);
        // an axis the layout does not have changes nothing
        let before = s.clone();
        s.apply(&l, EV_ABS, 0x30, 100);
        assert_eq!(s, before);
    }

    #[test]
    fn pads_without_a_right_stick_pair_use_z_and_rz() {
        let mut ranges = vec![None; ABS_COUNT];
        for c in [ABS_X, ABS_Y, ABS_Z, ABS_RZ] {
            ranges[c as usize] = Some(AxisRange { min: 0, max: 255 });
        }
        let l = PadLayout::new(ranges);
        assert_eq!(l.right, (ABS_Z, ABS_RZ));
        let mut s = PadState::default();
        s.apply(&l, EV_ABS, ABS_RZ, 0);
        assert_eq!(s.axes.right_y, 1.0);
        assert_eq!(pad_layout().right, (ABS_RX, ABS_RY));
    }

    #[test]
    fn buttons_and_the_hat_are_keys() {
        let l = pad_layout();
        let mut s = PadState::default();
        let want = [(BTN_START, '1'), (BTN_SELECT, '0'), (BTN_DPAD_UP, 'r'), (BTN_DPAD_DOWN, 'v')];
        for (code, key) in want.into_iter().chain([(BTN_NORTH, 'l'), (BTN_SOUTH, 's')]) {
            assert_eq!(s.apply(&l, EV_KEY, code, 1), Some(key), "{code:#x}");
            assert_eq!(s.apply(&l, EV_KEY, code, 2), None, "auto-repeat is not a press");
            assert_eq!(s.apply(&l, EV_KEY, code, 0), None, "release");
        }
        assert_eq!(s.apply(&l, EV_KEY, 0x131, 1), None, "east has no key");
        // the hat: one key as it leaves the centre, none while held or on release
        assert_eq!(s.apply(&l, EV_ABS, ABS_HAT0Y, -1), Some('r'));
        assert_eq!(s.apply(&l, EV_ABS, ABS_HAT0Y, -1), None);
        assert_eq!(s.apply(&l, EV_ABS, ABS_HAT0Y, 0), None);
        assert_eq!(s.apply(&l, EV_ABS, ABS_HAT0Y, 1), Some('v'));
        assert_eq!(s.axes, PadAxes::default(), "the hat is not a stick");
    }

    #[test]
    fn kernel_records_decode() {
        // SAFETY: input_event is plain integers; zeroed is a valid value.
        let mut ev: libc::input_event = unsafe { std::mem::zeroed() };
        ev.type_ = EV_ABS;
        ev.code = ABS_RY;
        ev.value = -1234;
        let size = std::mem::size_of::<libc::input_event>();
        // SAFETY: reading the struct's own bytes.
        let bytes = unsafe { std::slice::from_raw_parts((&ev as *const libc::input_event).cast::<u8>(), size) };
        assert_eq!(decode_event(bytes), Some((EV_ABS, ABS_RY, -1234)));
        assert_eq!(decode_event(&bytes[1..]), None);
    }

    #[test]
    fn ioctl_numbers_match_the_kernel_headers() {
        // EVIOCGBIT(EV_KEY, 96), EVIOCGABS(ABS_X) and EVIOCGNAME(256) as the C headers give them
        assert_eq!(ioc_read(0x20 + EV_KEY as u32, KEY_COUNT / 8), 0x8060_4521);
        assert_eq!(ioc_read(0x40, std::mem::size_of::<libc::input_absinfo>()), 0x8018_4540);
        assert_eq!(ioc_read(0x06, 256), 0x8100_4506);
    }

    #[test]
    fn event_devices_are_in_kernel_order_and_others_ignored() {
        let dir = std::env::temp_dir().join(format!("cavepi-gamepad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for n in ["event10", "event2", "js0", "mouse0", "event0"] {
            std::fs::write(dir.join(n), b"").unwrap();
        }
        let names: Vec<_> = event_devices(&dir).iter().map(|p| p.file_name().unwrap().to_owned()).collect();
        assert_eq!(names, ["event0", "event2", "event10"]);
        // regular files are not gamepads
        assert!(Device::open(&dir.join("event0")).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

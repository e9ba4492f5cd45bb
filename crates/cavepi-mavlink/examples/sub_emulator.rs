//! A standalone ArduSub-like vehicle on UDP for MAVProxy, QGroundControl or pymavlink, flying a
//! toy plant (depth rate from z, yaw rate from r). See docs/mavlink.md.
//!
//! ```sh
//! cargo run --release -p cavepi-mavlink --example sub_emulator -- --bind 127.0.0.1:14551
//! mavproxy.py --master=udpout:127.0.0.1:14551            # or pymavlink 'udpout:127.0.0.1:14551'
//! cargo run --release -p cavepi-mavlink --example sub_emulator -- --to 127.0.0.1:14550   # QGC
//! ```
//!
//! Options: `--bind ADDR` (default 127.0.0.1:14551), `--to HOST:PORT` (send to a fixed peer, e.g.
//! QGroundControl's 14550, instead of answering the last sender), `--seconds S` (stop after S s;
//! default: run until killed). Events are printed on stderr as they happen.

use cavepi_mavlink::{EmulatorConfig, SubEmulator, SubState, UdpSub};
use std::sync::atomic::AtomicBool;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let get = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let bind = get("--bind").unwrap_or_else(|| "127.0.0.1:14551".into());
    let seconds: Option<f64> = get("--seconds").map(|s| s.parse().expect("--seconds takes a number"));
    let sub = match get("--to") {
        Some(peer) => UdpSub::bind_sending_to(bind.as_str(), peer.as_str(), EmulatorConfig::default()),
        None => UdpSub::bind(bind.as_str(), EmulatorConfig::default()),
    }
    .unwrap_or_else(|e| panic!("cannot bind {bind}: {e}"));
    eprintln!("ArduSub-like emulator on udp {} (system 1), Ctrl-C to stop", sub.local_addr());
    let (mut depth_m, mut yaw_rad, mut last_s) = (0.0_f64, 0.0_f64, 0.0_f64);
    let (mut armed, mut mode) = (false, String::new());
    let stop = AtomicBool::new(false);
    let plant = |now_s: f64, emu: &mut SubEmulator| {
        let dt = (now_s - last_s).max(0.0);
        last_s = now_s;
        let s = emu.sticks(now_s);
        depth_m = (depth_m - (s.z as f64 - 500.0) / 500.0 * 0.5 * dt).max(0.0);
        yaw_rad += s.r as f64 / 1000.0 * dt;
        if emu.armed() != armed || emu.mode().name() != mode {
            armed = emu.armed();
            mode = emu.mode().name().to_string();
            eprintln!("t={now_s:7.2} s  {}  {mode}  depth {depth_m:.2} m", if armed { "ARMED" } else { "disarmed" });
        }
        if seconds.is_some_and(|s| now_s > s) {
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        SubState { yaw_rad, yaw_rate_rps: s.r as f64 / 1000.0, ..SubState::at_depth(depth_m) }
    };
    let report = sub.run(plant, &stop).expect("serve loop");
    for e in &report.events {
        eprintln!("{e:?}");
    }
    eprintln!("{} messages in, {} out", report.messages_in, report.messages_out);
}

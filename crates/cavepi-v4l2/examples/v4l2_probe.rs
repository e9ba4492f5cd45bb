//! Manual check on a real camera (not run in CI; there is no device on the build machine):
//!
//! ```sh
//! cargo run --release -p cavepi-v4l2 --example v4l2_probe -- /dev/video0   # or: -- 0
//! ```
//!
//! Prints the capabilities, the formats offered, the format the driver set for 640 x 480 at
//! 30 fps, then grabs 60 frames and prints the measured rate (from the buffer timestamps and the
//! wall clock), dropped frames (sequence gaps) and the mean RGB of the last frame.

use cavepi_v4l2::{device_path, fourcc_str, Camera, Config};
use std::time::{Duration, Instant};

fn main() {
    let spec = std::env::args().nth(1).unwrap_or_else(|| "/dev/video0".into());
    let frames: usize = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(60);
    if let Err(e) = probe(&spec, frames.max(2)) {
        eprintln!("v4l2_probe: {e}");
        std::process::exit(1);
    }
}

fn probe(spec: &str, n: usize) -> Result<(), cavepi_v4l2::Error> {
    let path = device_path(spec)?;
    let t_open = Instant::now();
    let mut cam = Camera::open(&path, &Config::default())?;
    let c = cam.capabilities();
    println!("device     {}", path.display());
    println!("driver     {} {}.{}.{}", c.driver, c.version.0, c.version.1, c.version.2);
    println!("card       {}", c.card);
    println!("bus        {}", c.bus_info);
    println!("caps       {:#010x} (this node {:#010x})", c.capabilities, c.device_caps);
    println!("formats");
    for f in cam.formats() {
        println!("  {:<5} {}{}", fourcc_str(f.fourcc), f.description, if f.compressed { " (compressed)" } else { "" });
    }
    println!("negotiated {} with {} buffers (open took {:?})", cam.format(), cam.buffer_count(), t_open.elapsed());
    let mut first: Option<(Duration, u32)> = None;
    let t0 = Instant::now();
    let mut last = None;
    for _ in 0..n {
        let f = cam.next_frame(Duration::from_secs(2))?;
        first.get_or_insert((f.timestamp, f.sequence));
        last = Some(f);
    }
    let wall = t0.elapsed().as_secs_f64();
    let (f, (ts0, seq0)) = (last.expect("n >= 2"), first.expect("n >= 2"));
    let span = f.timestamp.saturating_sub(ts0).as_secs_f64();
    let seqs = f.sequence.wrapping_sub(seq0);
    println!(
        "{n} frames {}x{}: {:.2} fps by buffer timestamps ({}), {:.2} fps by wall clock, {} dropped",
        f.width,
        f.height,
        if span > 0.0 { (n - 1) as f64 / span } else { f64::NAN },
        if f.monotonic { "CLOCK_MONOTONIC" } else { "driver clock" },
        n as f64 / wall,
        (seqs as usize).saturating_sub(n - 1)
    );
    let px = (f.width * f.height) as f64;
    let mean: Vec<String> = (0..3)
        .map(|c| format!("{:.1}", f.rgb.iter().skip(c).step_by(3).map(|&v| v as f64).sum::<f64>() / px))
        .collect();
    println!("last frame mean RGB ({})", mean.join(", "));
    Ok(())
}

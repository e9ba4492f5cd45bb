//! Frames per second of the simple and the physical renderer at 640x480 and 256x256, and of
//! the worlds with scene content (a measurement, not a test:
//! `cargo run --release -p cavepi-sim --example render_fps`).

use cavepi_core::frames::{Euler, Vec3};
use cavepi_sim::render::{render_physical, BodyView, Motion};
use cavepi_sim::sensors::CameraParams;
use cavepi_sim::world::World;

fn main() {
    if std::env::args().nth(1).as_deref() != Some("--scene-only") {
        frames_per_second();
    }
    scene_worlds();
}

/// Frames per second of the worlds with scene content, each with its own renderer
/// (physical optics, height-map floor, strands and markers), over their lines.
fn scene_worlds() {
    for name in ["tank-rectangle", "spring-current", "cave-grotto"] {
        let world = World::load(name).unwrap();
        // the physical worlds also without shadows, to show what the shadow maps cost
        let mut variants = vec![("its own renderer", world.clone())];
        if let Some(o) = &world.optics {
            let mut flat = world.clone();
            flat.optics = Some(cavepi_sim::optics::Optics { shadows: false, ..o.clone() });
            variants.push(("no shadows", flat));
        }
        for (w, h) in [(640, 480), (256, 256)] {
            let cam = CameraParams { width_px: w, height_px: h, ..CameraParams::default() };
            let n = if w > 300 { 20 } else { 80 };
            for (what, world) in &variants {
                let t0 = std::time::Instant::now();
                for k in 0..n {
                    cavepi_sim::render::render_on_line(world, &cam, k as f64 / n as f64, 0.05, 0.1, Some(k));
                }
                println!("{name} {w}x{h}: {:.1} fps ({what})", n as f64 / t0.elapsed().as_secs_f64());
            }
        }
    }
}

/// Frames per second of the simple and the physical renderer on tank-rectangle (all cores):
/// `cargo run --release -p cavepi-sim --example render_fps`.
fn frames_per_second() {
    let simple = World::load("tank-rectangle").unwrap();
    let mut spec = simple.spec.clone();
    spec.optics = Some(cavepi_sim::optics::OpticsSpec { water: Some("tank".into()), ..Default::default() });
    let phys = World::new(spec);
    let motion = Motion { vel_ned_mps: [0.2, 0.0, 0.0], rates_body_rps: [0.0, 0.0, 0.3] };
    for (w, h) in [(640, 480), (256, 256)] {
        let cam = CameraParams { width_px: w, height_px: h, ..CameraParams::default() };
        let time = |f: &dyn Fn(u64)| {
            let n = if w > 300 { 40 } else { 150 };
            let t0 = std::time::Instant::now();
            for k in 0..n {
                f(k);
            }
            n as f64 / t0.elapsed().as_secs_f64()
        };
        let fps_simple = time(&|k| {
            cavepi_sim::render::render_on_line(&simple, &cam, 0.01 * k as f64, 0.05, 0.1, Some(k));
        });
        let fps_phys = time(&|k| {
            cavepi_sim::render::render_on_line(&phys, &cam, 0.01 * k as f64, 0.05, 0.1, Some(k));
        });
        let mut o = phys.optics.clone().unwrap();
        o.snow_per_m3 = 2000.0;
        o.blur_subframes = 3;
        let fps_full = time(&|k| {
            let view = BodyView::down(&cam, Vec3::new(1.0, 0.5, 0.35), Euler::new(0.0, 0.0, 0.01 * k as f64));
            render_physical(&phys, &cam.pinhole(), &view, &o, Some(&motion), Some(k));
        });
        println!(
            "{w}x{h}: simple {fps_simple:.1} fps, physical (tank preset) {fps_phys:.1} fps, \
             physical + snow 2000/m^3 + 3-sub-frame blur {fps_full:.1} fps"
        );
    }
}

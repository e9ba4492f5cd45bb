//! The vehicle's motion reaches the camera: a frame captured while moving is blurred when the
//! world's optics ask for sub-frames, and is the still frame when they do not.

use cavepi_core::frames::Euler;
use cavepi_sim::render::Motion;
use cavepi_sim::runner::RunConfig;
use cavepi_sim::twin::{CameraKind, CameraSnapshot};
use cavepi_sim::world::World;

fn snapshot(world: &World, motion: Motion) -> Vec<u8> {
    let p = world.caveline.point_at(2.0);
    let snap = CameraSnapshot {
        t_s: 0.0,
        camera: CameraKind::Down,
        body_ned_m: [p[0], p[1], world.spec.mission.target_depth_m],
        attitude: Euler::new(0.0, 0.0, 0.3),
        noise_seed: 5,
        motion,
    };
    let mut cfg = RunConfig::default();
    cfg.sensors.down_camera.width_px = 96;
    cfg.sensors.down_camera.height_px = 72;
    snap.render(world, &cfg).image.data
}

#[test]
fn moving_camera_blurs_only_with_sub_frames() {
    let fast = Motion { vel_ned_mps: [0.6, 0.2, 0.0], rates_body_rps: [0.0, 0.0, 0.8] };
    let mut world = World::load("spring-current").unwrap();
    let optics = world.optics.as_mut().expect("spring-current has [optics]");
    optics.blur_subframes = 1;
    optics.exposure_time_s = 1.0 / 20.0;
    assert_eq!(snapshot(&world, Motion::default()), snapshot(&world, fast), "one sub-frame: no blur");

    world.optics.as_mut().unwrap().blur_subframes = 5;
    let still = snapshot(&world, Motion::default());
    let moving = snapshot(&world, fast);
    let differ = still.iter().zip(&moving).filter(|(a, b)| a.abs_diff(**b) > 8).count();
    assert!(
        differ > still.len() / 50,
        "a fast turn over the rope changes the frame: {differ} of {} values",
        still.len()
    );
    // blur averages: the moving frame has less high-frequency energy along rows
    let grad = |v: &[u8]| v.windows(6).map(|w| (w[0] as i32 - w[3] as i32).unsigned_abs() as u64).sum::<u64>();
    assert!(grad(&moving) < grad(&still), "blurred {} vs still {}", grad(&moving), grad(&still));
}

//! The twin's cameras: an exact pinhole ray caster with simple shading.
//!
//! Geometry is exact: every pixel's ray (through the pixel centre) is intersected with the
//! floor (analytically when flat, by marching and bisection otherwise), the walls (vertical
//! planes), the water surface and the rope (a chain of capsules). The rope's true mask is
//! the set of pixels whose nearest hit is the rope, so a rope at a known position lands
//! exactly on the pixels [`cavepi_core::frames::Pinhole::project`] predicts.
//!
//! Shading is deliberately simple by default (Lambert from a light at the camera, ambient,
//! a range-dependent blend towards the water colour, Gaussian pixel noise). A world with an
//! `[optics]` table, or a call to [`render_physical`], gets the physically based underwater
//! model of [`crate::optics`] on the same geometry (docs/rendering.md).
//!
//! Rope rasterisation: each capsule is projected to an image-space bounding box and only
//! the pixels inside it are ray-tested, so the cost grows with the rope's image area, not
//! with the number of segments times the number of pixels.
//!
//! The code: ray-surface intersections and the nearest hit (`raycast`), the image-space
//! bounding boxes and per-row ray tests of the rope and scene objects (`raster`), what a hit
//! looks like (`material`), the physical model (`physical`) with its shadow maps (`shadow`)
//! and lens distortion (`lens`); the simple shading and the public entry points are here.

mod lens;
mod material;
mod physical;
mod raster;
mod raycast;
mod shadow;

pub use physical::{render_physical, BodyView, Motion};
pub use raycast::{first_hit, first_hit_class};

use crate::world::World;
use cavepi_core::frames::{Mat3, Pinhole, Vec3};
use cavepi_core::messages::{GrayImage, RgbImage};
use cavepi_core::rng::Rng;
use material::surface;
use raster::{object_boxes, object_row, rope_boxes, rope_row, row_rays};
use raycast::{primary, wall_reach, Hit};

/// Where a camera looks from and along: its optical frame in NED.
#[derive(Debug, Clone, Copy)]
pub struct CameraPose {
    /// Optical centre, NED m.
    pub pos_ned_m: Vec3,
    /// Rotation optical -> NED.
    pub rot_opt_to_ned: Mat3,
}

/// Shading options.
#[derive(Debug, Clone, Copy)]
pub struct Shading {
    /// Fraction of light that is ambient (0..1).
    pub ambient: f64,
    /// Gaussian pixel noise, standard deviation as a fraction of full scale (facts: 0.01).
    pub noise_sd: f64,
}

impl Default for Shading {
    fn default() -> Self {
        Self { ambient: 0.35, noise_sd: 0.01 }
    }
}

/// A rendered frame.
#[derive(Debug, Clone)]
pub struct Render {
    /// The colour image.
    pub image: RgbImage,
    /// The rope's true mask (255 where the nearest surface is the rope).
    pub rope_mask: GrayImage,
    /// The class of the nearest surface of every pixel ([`crate::scene::class`]: 0
    /// background, 1 caveline, 2 arrow, ...); where it is 1 the rope mask is 255.
    pub class_mask: GrayImage,
}

fn shade(base: [f64; 3], lambert: f64, range_m: f64, world: &World, sh: &Shading) -> [f64; 3] {
    let light = sh.ambient + (1.0 - sh.ambient) * lambert.clamp(0.0, 1.0) / (1.0 + 0.15 * range_m * range_m);
    let k = (-world.spec.water.attenuation_per_m * range_m).exp();
    let w = world.spec.water.color_rgb;
    let mut out = [0.0; 3];
    for c in 0..3 {
        out[c] = base[c] * light * k + w[c] as f64 * (1.0 - k);
    }
    out
}

/// A table of standard normal samples: pixel noise draws an index per sample from the
/// frame's seeded generator instead of running Box-Muller (a log and a square root) 900,000
/// times a frame. 65,536 entries are far more than the eye or a detector can tell apart.
fn normal_table() -> &'static [f64] {
    static TABLE: std::sync::OnceLock<Vec<f64>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut g = Rng::new(0x006e_6f69_7365, 0);
        (0..1 << 16).map(|_| g.normal()).collect()
    })
}

/// Renders one frame of `cam` at `pose`. With `noise_seed` the image gets Gaussian pixel
/// noise (sd `sh.noise_sd`) from a generator seeded per row by `(noise_seed, row)`, so the
/// frame is the same whatever the number of threads rendering it.
///
/// The hook for the physical model: a world with `[optics]` is rendered by
/// [`render_physical`] instead (its lights placed as if `pose` were the down camera at its
/// default mount, [`BodyView::from_down_camera`]; `sh` is then unused).
pub fn render(world: &World, cam: &Pinhole, pose: &CameraPose, sh: &Shading, noise_seed: Option<u64>) -> Render {
    render_moving(world, cam, pose, sh, None, noise_seed)
}

/// [`render`] of a camera that moves at `motion` during the exposure: with a world's
/// `[optics]` and `blur_subframes` > 1 the frame is motion-blurred (the closed loop passes the
/// vehicle's velocity and rates); the simple shading has no exposure and ignores `motion`.
pub fn render_moving(
    world: &World,
    cam: &Pinhole,
    pose: &CameraPose,
    sh: &Shading,
    motion: Option<&Motion>,
    noise_seed: Option<u64>,
) -> Render {
    use rayon::prelude::*;
    if let Some(optics) = &world.optics {
        return render_physical(world, cam, &BodyView::from_down_camera(pose), optics, motion, noise_seed);
    }
    let w = cam.width_px as usize;
    let o = pose.pos_ned_m;
    // 1. each rope capsule's bounding box in the image (its part in front of the lens)
    let boxes = rope_boxes(world, cam, pose);
    let reach = wall_reach(world, &pose.pos_ned_m);
    // 2. every row: nearest of rope, floor, walls and surface, then shading and noise
    let objs = object_boxes(world, cam, pose);
    let mut image = RgbImage::new(cam.width_px, cam.height_px);
    let mut mask = GrayImage::new(cam.width_px, cam.height_px);
    let mut classes = GrayImage::new(cam.width_px, cam.height_px);
    let table = normal_table();
    let noise_sd = sh.noise_sd * 255.0;
    image
        .data
        .par_chunks_mut(3 * w)
        .zip(mask.data.par_chunks_mut(w))
        .zip(classes.data.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, ((img_row, mask_row), class_row))| {
            let mut rng = noise_seed.map(|s| Rng::new(s, v as u64));
            let rays = row_rays(cam, pose, v, 0, w);
            let rope_t = rope_row(world, pose, &boxes, v, &rays, 0);
            let obj = object_row(world, pose, &objs, v, &rays, 0);
            for (u, &d) in rays.iter().enumerate() {
                let (hit, best_t) = primary(world, &o, &d, rope_t[u], obj[u], Some(&reach));
                let p = o + d * best_t;
                let rgb = match hit {
                    Hit::None => {
                        let c = world.spec.water.color_rgb;
                        [c[0] as f64, c[1] as f64, c[2] as f64]
                    }
                    Hit::Surface => shade([200.0, 220.0, 230.0], 1.0, best_t, world, sh),
                    _ => {
                        let sf = surface(world, hit, &p);
                        class_row[u] = sf.class_id;
                        let n = sf.normal;
                        let lam = match hit {
                            Hit::Floor => -(d.x * n.x + d.y * n.y + d.z * n.z),
                            Hit::Wall(_) => (d.x * n.x + d.y * n.y).abs(),
                            Hit::Rope(..) => {
                                mask_row[u] = 255;
                                -d.dot(&n)
                            }
                            _ => d.dot(&n).abs(),
                        };
                        shade(sf.rgb, lam, best_t, world, sh)
                    }
                };
                let px = &mut img_row[3 * u..3 * u + 3];
                for c in 0..3 {
                    let noise = match rng.as_mut() {
                        Some(g) => noise_sd * table[(g.next_u64() >> 48) as usize],
                        None => 0.0,
                    };
                    // + 0.5 and truncation round the non-negative clamped value
                    px[c] = ((rgb[c] + noise).clamp(0.0, 255.0) + 0.5) as u8;
                }
            }
        });
    Render { image, rope_mask: mask, class_mask: classes }
}

/// The down camera's frame with the vehicle's body origin at `body_ned_m` and attitude `att`
/// (the camera's mounting and noise from `cam`).
pub fn render_down(
    world: &World,
    cam: &crate::sensors::CameraParams,
    body_ned_m: Vec3,
    att: cavepi_core::frames::Euler,
    noise_seed: Option<u64>,
) -> Render {
    if let Some(optics) = &world.optics {
        return render_physical(world, &cam.pinhole(), &BodyView::down(cam, body_ned_m, att), optics, None, noise_seed);
    }
    let r_nb = att.rot_body_to_ned();
    let pose = CameraPose {
        pos_ned_m: body_ned_m + r_nb * Vec3::from(cam.pos_body_m),
        rot_opt_to_ned: r_nb * cavepi_core::frames::rot_down_optical_to_body(),
    };
    let shading = Shading { noise_sd: cam.noise_sd, ..Shading::default() };
    render(world, &cam.pinhole(), &pose, &shading, noise_seed)
}

/// The down camera's frame over the line: the vehicle level at the mission's target depth,
/// at arc-length fraction `frac` of the line, `lateral_m` to starboard of it, heading along
/// it plus `yaw_offset_rad`. For test images, benchmarks and data sets.
pub fn render_on_line(
    world: &World,
    cam: &crate::sensors::CameraParams,
    frac: f64,
    lateral_m: f64,
    yaw_offset_rad: f64,
    noise_seed: Option<u64>,
) -> Render {
    let line = &world.caveline;
    let s = frac * line.length_m();
    let p = line.point_at(s);
    let q = line.point_at(s + 0.05);
    let yaw = (q[1] - p[1]).atan2(q[0] - p[0]) + yaw_offset_rad;
    let (sy, cy) = yaw.sin_cos();
    let pos = Vec3::new(p[0] - sy * lateral_m, p[1] + cy * lateral_m, world.spec.mission.target_depth_m);
    render_down(world, cam, pos, cavepi_core::frames::Euler::new(0.0, 0.0, yaw), noise_seed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{World, WorldSpec};

    pub(super) fn world_with_line(points: &str, extra: &str) -> World {
        let text = format!(
            "name = \"t\"\n[water]\ndepth_m = 2.0\n{extra}\n[caveline]\npoints_m = {points}\ndiameter_m = 0.04\n[vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n"
        );
        World::new(WorldSpec::from_toml(&text, "test").unwrap())
    }

    fn down_pose(n: f64, e: f64, d: f64, yaw: f64) -> CameraPose {
        let r = cavepi_core::frames::Euler::new(0.0, 0.0, yaw).rot_body_to_ned();
        CameraPose {
            pos_ned_m: Vec3::new(n, e, d),
            rot_opt_to_ned: r * cavepi_core::frames::rot_down_optical_to_body(),
        }
    }

    /// The rope's centre line lands where the pinhole model predicts.
    #[test]
    fn rope_lands_on_predicted_pixels() {
        // a rope along north at e = 0.3, on a 2 m floor, seen from 1 m above it
        let world = world_with_line("[[-3.0, 0.3], [3.0, 0.3]]", "");
        let cam = Pinhole::from_hfov(640, 480, 1.396);
        let pose = down_pose(0.0, 0.0, 1.0, 0.0);
        let out = render(&world, &cam, &pose, &Shading::default(), None);
        // rope centre at depth 2 - 0.02 = 1.98: optical (x fwd, y right, z down) = (n, 0.3, 0.98)
        let z = 0.98;
        let v_pred = cam.cy_px + cam.fy_px * 0.3 / z;
        let half_px = 0.02 * cam.fy_px / z; // apparent half-width (top of the rope is nearer)
        for &u in &[50usize, 320, 600] {
            let col: Vec<usize> = (0..480).filter(|&v| out.rope_mask.get(u as u32, v as u32) > 0).collect();
            assert!(!col.is_empty(), "no rope in column {u}");
            let centre = 0.5 * (col[0] as f64 + *col.last().unwrap() as f64 + 1.0);
            assert!((centre - v_pred).abs() < 1.0, "column {u}: rope centre {centre}, predicted {v_pred}");
            let width = col.len() as f64;
            assert!((width - 2.0 * half_px).abs() < 2.5, "width {width} vs {}", 2.0 * half_px);
        }
    }

    /// A yawed vehicle sees the same rope rotated in the image.
    #[test]
    fn yaw_rotates_image() {
        let world = world_with_line("[[-3.0, 0.0], [3.0, 0.0]]", "");
        let cam = Pinhole::from_hfov(320, 240, 1.396);
        // yaw 90 deg: the rope (along north) now runs along image v
        let out =
            render(&world, &cam, &down_pose(0.0, 0.0, 1.0, std::f64::consts::FRAC_PI_2), &Shading::default(), None);
        let row: Vec<u32> = (0..320).filter(|&u| out.rope_mask.get(u, 120) > 0).collect();
        assert!(!row.is_empty());
        let centre = 0.5 * (row[0] as f64 + *row.last().unwrap() as f64 + 1.0);
        assert!((centre - 160.0).abs() < 1.0, "{centre}");
        // and the rope is red in the image
        let k = 3 * (120 * 320 + row[row.len() / 2] as usize);
        assert!(out.image.data[k] > out.image.data[k + 1] + 60);
    }
}

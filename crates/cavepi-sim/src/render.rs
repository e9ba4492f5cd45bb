//! The twin's cameras: an exact pinhole ray caster with simple shading.
//!
//! Geometry is exact: every pixel's ray (through the pixel centre) is intersected with the
//! floor (analytically when flat, by marching and bisection otherwise), the walls (vertical
//! planes), the water surface and the rope (a chain of capsules). The rope's true mask is
//! the set of pixels whose nearest hit is the rope, so a rope at a known position lands
//! exactly on the pixels [`cavepi_core::frames::Pinhole::project`] predicts.
//!
//! Shading is deliberately simple (Lambert from a light at the camera, ambient, a
//! range-dependent blend towards the water colour, Gaussian pixel noise); physically based
//! underwater optics are a later layer on the same geometry.
//!
//! Rope rasterisation: each capsule is projected to an image-space bounding box and only
//! the pixels inside it are ray-tested, so the cost grows with the rope's image area, not
//! with the number of segments times the number of pixels.

use crate::world::World;
use cavepi_core::frames::{Mat3, Pinhole, Vec3};
use cavepi_core::messages::{GrayImage, RgbImage};
use cavepi_core::rng::Rng;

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
}

#[derive(Clone, Copy)]
enum Hit {
    None,
    Floor,
    Wall(usize),
    Surface,
    Rope([f64; 3]),
}

const MAX_RANGE_M: f64 = 60.0;

/// Ray against a capsule of radius `r` from `a` to `b` (unit direction `d`). Returns `t`.
/// After Quilez's capsule intersection.
fn ray_capsule(o: &Vec3, d: &Vec3, a: &Vec3, b: &Vec3, r: f64) -> Option<f64> {
    let ba = b - a;
    let oa = o - a;
    let baba = ba.dot(&ba);
    let bard = ba.dot(d);
    let baoa = ba.dot(&oa);
    let rdoa = d.dot(&oa);
    let oaoa = oa.dot(&oa);
    let qa = baba - bard * bard;
    let qb = baba * rdoa - baoa * bard;
    let qc = baba * oaoa - baoa * baoa - r * r * baba;
    let h = qb * qb - qa * qc;
    if h >= 0.0 && qa > 1e-12 {
        let t = (-qb - h.sqrt()) / qa;
        let y = baoa + t * bard;
        if y > 0.0 && y < baba && t > 0.0 {
            return Some(t);
        }
    }
    // end caps
    for c in [a, b] {
        let oc = o - c;
        let bb = d.dot(&oc);
        let cc = oc.dot(&oc) - r * r;
        let hh = bb * bb - cc;
        if hh > 0.0 {
            let t = -bb - hh.sqrt();
            if t > 0.0 {
                return Some(t);
            }
        }
    }
    None
}

/// Distance along the ray to the floor, or `None` within [`MAX_RANGE_M`].
fn ray_floor(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    if let crate::world::Floor::Flat(depth) = world.floor {
        if d.z <= 1e-12 {
            return None;
        }
        let t = (depth - o.z) / d.z;
        return (t > 0.0 && t < MAX_RANGE_M).then_some(t);
    }
    if let crate::world::Floor::Slopes { axis, profile } = &world.floor {
        return ray_slopes(*axis, profile, o, d);
    }
    ray_march(world, o, d)
}

/// The general floor intersection: march in 2 cm steps, then bisect. The reference for
/// the analytic paths, and the path for height maps.
fn ray_march(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    let below = |t: f64| {
        let p = o + d * t;
        p.z - world.floor.depth_m(p.x, p.y)
    };
    if below(0.0) >= 0.0 {
        return Some(0.0);
    }
    let step = 0.02;
    let mut t0 = 0.0;
    let mut t = step;
    while t < MAX_RANGE_M {
        if below(t) >= 0.0 {
            let (mut lo, mut hi) = (t0, t);
            for _ in 0..20 {
                let mid = 0.5 * (lo + hi);
                if below(mid) >= 0.0 {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            return Some(hi);
        }
        // the ray can only reach the floor by going down or by the floor rising
        if d.z < 0.0 && o.z + d.z * t < 0.0 {
            return None;
        }
        t0 = t;
        t += step;
    }
    None
}

/// Exact intersection with a piecewise-planar floor (a depth profile along one axis):
/// each linear piece, and the two flat extensions past the ends, is a plane.
fn ray_slopes(axis: crate::world::Axis, profile: &[[f64; 2]], o: &Vec3, d: &Vec3) -> Option<f64> {
    let (oc, dc) = match axis {
        crate::world::Axis::North => (o.x, d.x),
        crate::world::Axis::East => (o.y, d.y),
    };
    let n = profile.len();
    let mut best: Option<f64> = None;
    // piece k spans [lo, hi] with depth f0 + s (c - c0); pieces 0 and n are the flat ends
    for k in 0..=n {
        let (lo, hi, c0, f0, s) = if k == 0 {
            (f64::NEG_INFINITY, profile[0][0], profile[0][0], profile[0][1], 0.0)
        } else if k == n {
            (profile[n - 1][0], f64::INFINITY, profile[n - 1][0], profile[n - 1][1], 0.0)
        } else {
            let (a, b) = (profile[k - 1], profile[k]);
            (a[0], b[0], a[0], a[1], (b[1] - a[1]) / (b[0] - a[0]))
        };
        let denom = d.z - s * dc;
        if denom.abs() < 1e-12 {
            continue;
        }
        let t = (f0 + s * (oc - c0) - o.z) / denom;
        let c = oc + dc * t;
        if t > 0.0 && t < MAX_RANGE_M && c >= lo - 1e-9 && c <= hi + 1e-9 && best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    }
    best
}

fn ray_walls(world: &World, o: &Vec3, d: &Vec3) -> Option<(f64, usize)> {
    let mut best: Option<(f64, usize)> = None;
    for (i, w) in world.walls.planes.iter().enumerate() {
        let (wn, we) = (w.b[0] - w.a[0], w.b[1] - w.a[1]);
        // solve o.xy + t d.xy = a + s (b - a)
        let det = d.x * (-we) - d.y * (-wn);
        if det.abs() < 1e-12 {
            continue;
        }
        let (rx, ry) = (w.a[0] - o.x, w.a[1] - o.y);
        let t = (rx * (-we) - ry * (-wn)) / det;
        let s = (d.x * ry - d.y * rx) / det;
        if t > 1e-9 && (0.0..=1.0).contains(&s) && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, i));
        }
    }
    best
}

fn shade(base: [u8; 3], lambert: f64, range_m: f64, world: &World, sh: &Shading) -> [f64; 3] {
    let light = sh.ambient + (1.0 - sh.ambient) * lambert.clamp(0.0, 1.0) / (1.0 + 0.15 * range_m * range_m);
    let k = (-world.spec.water.attenuation_per_m * range_m).exp();
    let w = world.spec.water.color_rgb;
    let mut out = [0.0; 3];
    for c in 0..3 {
        out[c] = base[c] as f64 * light * k + w[c] as f64 * (1.0 - k);
    }
    out
}

/// Range to the first surface (floor, wall, rope; not the water surface) along a unit ray.
pub fn first_hit(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    let mut best = ray_floor(world, o, d);
    if let Some((t, _)) = ray_walls(world, o, d) {
        best = Some(best.map_or(t, |b: f64| b.min(t)));
    }
    let line = &world.caveline;
    for i in 0..line.n_segments() {
        let (a, b) = line.segment(i);
        if let Some(t) = ray_capsule(o, d, &Vec3::new(a[0], a[1], a[2]), &Vec3::new(b[0], b[1], b[2]), line.radius_m) {
            best = Some(best.map_or(t, |x: f64| x.min(t)));
        }
    }
    best
}

/// A rope capsule's image-space bounding box and its end points (NED).
struct RopeBox {
    a: Vec3,
    b: Vec3,
    u0: usize,
    u1: usize,
    v0: usize,
    v1: usize,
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
pub fn render(world: &World, cam: &Pinhole, pose: &CameraPose, sh: &Shading, noise_seed: Option<u64>) -> Render {
    use rayon::prelude::*;
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let o = pose.pos_ned_m;
    let r = pose.rot_opt_to_ned;
    let ned_to_opt = r.transpose();
    // 1. each rope capsule's bounding box in the image (its part in front of the lens)
    let line = &world.caveline;
    let rad = line.radius_m;
    let mut boxes = Vec::new();
    for i in 0..line.n_segments() {
        let (a, b) = line.segment(i);
        let (a, b) = (Vec3::new(a[0], a[1], a[2]), Vec3::new(b[0], b[1], b[2]));
        let (mut ao, mut bo) = (ned_to_opt * (a - o), ned_to_opt * (b - o));
        let near = 0.02;
        if ao.z < near && bo.z < near {
            continue;
        }
        // clip the part behind the lens so the bounding box stays finite
        if ao.z < near {
            let t = (near - ao.z) / (bo.z - ao.z);
            ao += (bo - ao) * t;
        } else if bo.z < near {
            let t = (near - bo.z) / (ao.z - bo.z);
            bo += (ao - bo) * t;
        }
        let (ua, va) = cam.project(&ao).unwrap();
        let (ub, vb) = cam.project(&bo).unwrap();
        let margin = rad * cam.fx_px.max(cam.fy_px) / ao.z.min(bo.z).max(near) + 2.0;
        let u0 = (ua.min(ub) - margin).floor().max(0.0) as usize;
        let v0 = (va.min(vb) - margin).floor().max(0.0) as usize;
        let u1 = ((ua.max(ub) + margin).ceil().max(0.0) as usize).min(w);
        let v1 = ((va.max(vb) + margin).ceil().max(0.0) as usize).min(h);
        if u0 < u1 && v0 < v1 {
            boxes.push(RopeBox { a, b, u0, u1, v0, v1 });
        }
    }
    // 2. every row: nearest of rope, floor, walls and surface, then shading and noise
    let mut image = RgbImage::new(cam.width_px, cam.height_px);
    let mut mask = GrayImage::new(cam.width_px, cam.height_px);
    let (floor_rgb, tile_m) = world.floor_look();
    let table = normal_table();
    let noise_sd = sh.noise_sd * 255.0;
    image.data.par_chunks_mut(3 * w).zip(mask.data.par_chunks_mut(w)).enumerate().for_each(
        |(v, (img_row, mask_row))| {
            let mut rng = noise_seed.map(|s| Rng::new(s, v as u64));
            let mut rope_t = vec![f64::INFINITY; w];
            for bx in boxes.iter().filter(|bx| (bx.v0..bx.v1).contains(&v)) {
                for (u, slot) in rope_t.iter_mut().enumerate().take(bx.u1).skip(bx.u0) {
                    let d = (r * cam.ray(u as f64 + 0.5, v as f64 + 0.5)).normalize();
                    if let Some(t) = ray_capsule(&o, &d, &bx.a, &bx.b, rad) {
                        if t < *slot {
                            *slot = t;
                        }
                    }
                }
            }
            for u in 0..w {
                let d = (r * cam.ray(u as f64 + 0.5, v as f64 + 0.5)).normalize();
                let mut best_t = MAX_RANGE_M;
                let mut hit = Hit::None;
                if let Some(t) = ray_floor(world, &o, &d) {
                    if t < best_t {
                        best_t = t;
                        hit = Hit::Floor;
                    }
                }
                if let Some((t, i)) = ray_walls(world, &o, &d) {
                    if t < best_t {
                        best_t = t;
                        hit = Hit::Wall(i);
                    }
                }
                if d.z < -1e-12 {
                    let t = -o.z / d.z;
                    if t > 0.0 && t < best_t {
                        best_t = t;
                        hit = Hit::Surface;
                    }
                }
                if rope_t[u] <= best_t {
                    best_t = rope_t[u];
                    let p = o + d * best_t;
                    hit = Hit::Rope([p.x, p.y, p.z]);
                }
                let p = o + d * best_t;
                let rgb = match hit {
                    Hit::None => {
                        let c = world.spec.water.color_rgb;
                        [c[0] as f64, c[1] as f64, c[2] as f64]
                    }
                    Hit::Floor => {
                        let n = world.floor.normal_ned(p.x, p.y);
                        let lam = -(d.x * n[0] + d.y * n[1] + d.z * n[2]);
                        let mut base = floor_rgb;
                        if tile_m > 0.0 {
                            let (qx, qy) = (p.x / tile_m, p.y / tile_m);
                            let (fx, fy) = (qx - qx.floor(), qy - qy.floor());
                            let grout = 0.006 / tile_m;
                            if fx < grout || fy < grout {
                                base = [base[0] / 2 + 20, base[1] / 2 + 20, base[2] / 2 + 20];
                            }
                        }
                        shade(base, lam, best_t, world, sh)
                    }
                    Hit::Wall(i) => {
                        let wp = &world.walls.planes[i];
                        let lam = (d.x * wp.normal[0] + d.y * wp.normal[1]).abs();
                        shade(wp.color_rgb, lam, best_t, world, sh)
                    }
                    Hit::Surface => shade([200, 220, 230], 1.0, best_t, world, sh),
                    Hit::Rope(q) => {
                        mask_row[u] = 255;
                        let nrm = rope_normal(world, &Vec3::new(q[0], q[1], q[2]));
                        shade(line.color_rgb, -d.dot(&nrm), best_t, world, sh)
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
        },
    );
    Render { image, rope_mask: mask }
}

fn rope_normal(world: &World, q: &Vec3) -> Vec3 {
    let line = &world.caveline;
    let mut best = (f64::INFINITY, Vec3::z());
    for i in 0..line.n_segments() {
        let (a, b) = line.segment(i);
        let (a, b) = (Vec3::new(a[0], a[1], a[2]), Vec3::new(b[0], b[1], b[2]));
        let ab = b - a;
        let t = ((q - a).dot(&ab) / ab.dot(&ab).max(1e-12)).clamp(0.0, 1.0);
        let c = a + ab * t;
        let dist = (q - c).norm();
        if dist < best.0 {
            best = (dist, (q - c) / dist.max(1e-12));
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{World, WorldSpec};

    fn world_with_line(points: &str, extra: &str) -> World {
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

    #[test]
    fn capsule_hits() {
        let o = Vec3::new(0.0, 0.0, 0.0);
        let d = Vec3::new(0.0, 0.0, 1.0);
        let t = ray_capsule(&o, &d, &Vec3::new(-1.0, 0.0, 2.0), &Vec3::new(1.0, 0.0, 2.0), 0.1).unwrap();
        assert!((t - 1.9).abs() < 1e-12);
        assert!(ray_capsule(&o, &d, &Vec3::new(-1.0, 0.5, 2.0), &Vec3::new(1.0, 0.5, 2.0), 0.1).is_none());
    }

    #[test]
    fn sloped_floor_is_hit() {
        let world = world_with_line(
            "[[-3.0, 0.0], [3.0, 0.0]]",
            "[floor]\nkind = \"slopes\"\naxis = \"north\"\nprofile_m = [[-1.0, 2.0], [1.0, 1.5]]",
        );
        let o = Vec3::new(0.0, 0.0, 0.5);
        let t = ray_floor(&world, &o, &Vec3::new(0.0, 0.0, 1.0)).unwrap();
        assert!((t - 1.25).abs() < 1e-6, "{t}");
        // the analytic piecewise-planar intersection agrees with marching + bisection
        let mut rng = Rng::new(5, 0);
        let mut compared = 0;
        for _ in 0..500 {
            let o = Vec3::new(4.0 * rng.uniform() - 2.0, rng.uniform() - 0.5, 0.2 + rng.uniform());
            let d = Vec3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.1).normalize();
            let (a, m) = (ray_floor(&world, &o, &d), ray_march(&world, &o, &d));
            assert_eq!(a.is_some(), m.is_some(), "{o:?} {d:?}");
            if let (Some(a), Some(m)) = (a, m) {
                assert!((a - m).abs() < 1e-5, "analytic {a} vs marched {m}");
                compared += 1;
            }
        }
        assert!(compared > 300);
    }
}

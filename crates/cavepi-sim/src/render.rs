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
    /// The class of the nearest surface of every pixel ([`crate::scene::class`]: 0
    /// background, 1 caveline, 2 arrow, ...); where it is 1 the rope mask is 255.
    pub class_mask: GrayImage,
}

#[derive(Clone, Copy)]
enum Hit {
    None,
    Floor,
    Wall(usize),
    Surface,
    /// The rope at a point (NED) on its segment of the given index.
    Rope([f64; 3], u32),
    /// Overhead rock.
    Ceiling,
    /// A scene object: a strand (index below the number of strands) or a marker after them,
    /// and for a strand the segment hit.
    Object(u32, u32),
}

/// What a primary hit looks like: albedo (0..255 per channel), class id and the surface
/// normal (not turned towards the camera; NED).
struct Surf {
    rgb: [f64; 3],
    class_id: u8,
    normal: Vec3,
}

fn rgb_f(c: [u8; 3]) -> [f64; 3] {
    [c[0] as f64, c[1] as f64, c[2] as f64]
}

/// Horizontal distance from (n, e) to the nearest wall.
fn wall_distance(world: &World, n: f64, e: f64) -> f64 {
    let mut best = f64::INFINITY;
    for w in &world.walls.planes {
        let (dn, de) = (w.b[0] - w.a[0], w.b[1] - w.a[1]);
        let l2 = dn * dn + de * de;
        let t = (((n - w.a[0]) * dn + (e - w.a[1]) * de) / l2).clamp(0.0, 1.0);
        let (x, y) = (n - w.a[0] - t * dn, e - w.a[1] - t * de);
        best = best.min(x * x + y * y);
    }
    best.sqrt()
}

/// [`wall_distance`] where it may be below `limit_m`, else infinity: a wall's line is never
/// farther than its segment, so a point more than `limit_m` (and a nanometre for rounding)
/// from every wall's line is that far from the walls, and is answered without the
/// segments. The comparisons with `limit_m` come out as with [`wall_distance`].
fn wall_distance_within(world: &World, n: f64, e: f64, limit_m: f64) -> f64 {
    let far = limit_m + 1e-9;
    let near = |w: &crate::world::WallPlane| ((n - w.a[0]) * w.normal[0] + (e - w.a[1]) * w.normal[1]).abs() < far;
    if world.walls.planes.iter().any(near) {
        wall_distance(world, n, e)
    } else {
        f64::INFINITY
    }
}

/// The look of the primary hit `hit` at `p` (not for [`Hit::None`] and [`Hit::Surface`]).
fn surface(world: &World, hit: Hit, p: &Vec3) -> Surf {
    use crate::scene::class;
    let (floor_rgb, tile_m) = world.floor_look();
    let scene = world.scene.as_ref();
    match hit {
        Hit::Floor => {
            let n = world.floor.normal_ned(p.x, p.y);
            match scene {
                None => Surf {
                    rgb: rgb_f(floor_base(p, floor_rgb, tile_m)),
                    class_id: class::BACKGROUND,
                    normal: Vec3::new(n[0], n[1], n[2]),
                },
                Some(sc) => {
                    let edge = sc.spec.tank_edge_m;
                    let wd = if edge > 0.0 { wall_distance_within(world, p.x, p.y, edge) } else { f64::INFINITY };
                    let (rgb, class_id, bump) = sc.floor_look([p.x, p.y, p.z], floor_rgb, tile_m, wd);
                    let normal = if bump == [0.0; 2] {
                        Vec3::new(n[0], n[1], n[2])
                    } else {
                        Vec3::new(n[0] - bump[0], n[1] - bump[1], n[2]).normalize()
                    };
                    Surf { rgb, class_id, normal }
                }
            }
        }
        Hit::Wall(i) => {
            let wp = &world.walls.planes[i];
            let normal = Vec3::new(wp.normal[0], wp.normal[1], 0.0);
            match scene {
                None => Surf { rgb: rgb_f(wp.color_rgb), class_id: class::WALL, normal },
                Some(sc) => {
                    let along = (p.x - wp.a[0]) * -wp.normal[1] + (p.y - wp.a[1]) * wp.normal[0];
                    let height = world.floor.depth_m(p.x, p.y) - p.z;
                    let (rgb, class_id) = sc.wall_look(along, [p.x, p.y, p.z], height, wp.color_rgb);
                    Surf { rgb, class_id, normal }
                }
            }
        }
        Hit::Rope(q, seg) => Surf {
            rgb: rgb_f(world.caveline.color_rgb),
            class_id: class::CAVELINE,
            normal: segment_normal(&world.caveline, seg, &Vec3::new(q[0], q[1], q[2])),
        },
        Hit::Ceiling => {
            let rgb = scene.map_or([90.0; 3], |sc| sc.ceiling_look(p.x, p.y));
            Surf { rgb, class_id: class::CEILING, normal: Vec3::new(0.0, 0.0, 1.0) }
        }
        Hit::Object(k, seg) => {
            let sc = scene.expect("objects come from a scene");
            let k = k as usize;
            if k < sc.strands.len() {
                let st = &sc.strands[k];
                let normal = segment_normal(&st.line, seg, p);
                Surf { rgb: st.albedo(seg as usize, p, &normal), class_id: st.class_id, normal }
            } else {
                let m = &sc.markers[k - sc.strands.len()];
                Surf { rgb: rgb_f(m.color_rgb), class_id: m.class_id, normal: Vec3::new(0.0, 0.0, -1.0) }
            }
        }
        Hit::None | Hit::Surface => Surf { rgb: [0.0; 3], class_id: class::BACKGROUND, normal: Vec3::z() },
    }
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
    // a world with `[scene]` gets the exact height-map intersection; one without keeps the
    // march it was rendered with before (bit for bit)
    if let (crate::world::Floor::Heightmap { origin, cell, depths, .. }, Some(_)) = (&world.floor, &world.scene) {
        return ray_heightmap(*origin, *cell, depths, o, d);
    }
    ray_march(world, o, d)
}

/// Exact intersection with a bilinear height map: walk the grid's cells along the ray (and
/// the clamped regions beyond its edges) and solve, in each, the quadratic that the
/// bilinear patch makes along a straight ray.
fn ray_heightmap(origin: [f64; 2], cell: f64, depths: &[Vec<f64>], o: &Vec3, d: &Vec3) -> Option<f64> {
    let (rows, cols) = (depths.len() as i64, depths[0].len() as i64);
    // region along an axis: -1 before the first node, n - 1 past the last, else the cell
    let region =
        |x: f64, x0: f64, n: i64| (crate::scene::floor_fast((x - x0) / cell).clamp(-1.0, (n - 1) as f64)) as i64;
    let (mut i, mut j) = (region(o.x, origin[0], rows), region(o.y, origin[1], cols));
    // reciprocals, so the walk multiplies instead of dividing at every cell
    let (inv_cell, inv_dx, inv_dy) = (1.0 / cell, 1.0 / d.x, 1.0 / d.y);
    let exit = |k: i64, n: i64, x0: f64, ox: f64, dx: f64, inv_dx: f64| {
        if dx > 0.0 && k < n - 1 {
            (x0 + (k + 1) as f64 * cell - ox) * inv_dx
        } else if dx < 0.0 && k >= 0 {
            (x0 + k as f64 * cell - ox) * inv_dx
        } else {
            f64::INFINITY
        }
    };
    // the patch of region k along an axis: (cell index, local coordinate at t = 0, its rate)
    let piece = |k: i64, n: i64, x0: f64, ox: f64, dx: f64| {
        if k < 0 {
            (0usize, 0.0, 0.0)
        } else if k >= n - 1 {
            ((n - 2) as usize, 1.0, 0.0)
        } else {
            (k as usize, (ox - (x0 + k as f64 * cell)) * inv_cell, dx * inv_cell)
        }
    };
    let mut t = 0.0;
    loop {
        let (ti_exit, tj_exit) =
            (exit(i, rows, origin[0], o.x, d.x, inv_dx), exit(j, cols, origin[1], o.y, d.y, inv_dy));
        let t_out = ti_exit.min(tj_exit).min(MAX_RANGE_M);
        let (ci, a0, sa) = piece(i, rows, origin[0], o.x, d.x);
        let (cj, b0, sb) = piece(j, cols, origin[1], o.y, d.y);
        let (d00, d10, d01, d11) = (depths[ci][cj], depths[ci + 1][cj], depths[ci][cj + 1], depths[ci + 1][cj + 1]);
        let (fb, fc, fd) = (d10 - d00, d01 - d00, d11 - d10 - d01 + d00);
        // below(t) = o.z + d.z t - f(a0 + sa t, b0 + sb t) = qa t^2 + qb t + qc
        let qa = -fd * sa * sb;
        let qb = d.z - fb * sa - fc * sb - fd * (a0 * sb + b0 * sa);
        let qc = o.z - d00 - fb * a0 - fc * b0 - fd * a0 * b0;
        let at = |x: f64| (qa * x + qb) * x + qc;
        if at(t) >= 0.0 {
            return Some(t);
        }
        let mut root: Option<f64> = None;
        if qa.abs() < 1e-12 * (qb.abs() + 1e-300) || qa == 0.0 {
            if qb > 0.0 {
                root = Some(-qc / qb);
            }
        } else {
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let sq = disc.sqrt();
                let q = -0.5 * (qb + qb.signum() * sq);
                let (r1, r2) = (q / qa, if q != 0.0 { qc / q } else { f64::INFINITY });
                let (lo, hi) = (r1.min(r2), r1.max(r2));
                root = [lo, hi].into_iter().find(|r| *r >= t);
            }
        }
        if let Some(r) = root {
            if r <= t_out {
                return Some(r.max(t)).filter(|r| *r > 0.0 || t == 0.0);
            }
        }
        // out of range, or going up through the surface
        if t_out >= MAX_RANGE_M || (d.z < 0.0 && o.z + d.z * t_out < 0.0) {
            return None;
        }
        t = t_out;
        if ti_exit <= tj_exit {
            i += if d.x > 0.0 { 1 } else { -1 };
        }
        if tj_exit <= ti_exit {
            j += if d.y > 0.0 { 1 } else { -1 };
        }
    }
}

/// The general floor intersection: march in 2 cm steps, then bisect. The reference for
/// the analytic paths, and the path for height maps.
///
/// On a height map the floor's slope is bounded ([`crate::world::Floor::Heightmap`]'s
/// `max_slope`), so from a point a gap `g` above the floor the ray cannot reach it for
/// `g / (d.z + max_slope |d_ne|)` metres: the steps in that stretch are taken without
/// evaluating the floor. The steps (and so the result) are the same as marching every one.
fn ray_march(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    let below = |t: f64| {
        let p = o + d * t;
        p.z - world.floor.depth_m(p.x, p.y)
    };
    let rate = match world.floor {
        crate::world::Floor::Heightmap { max_slope, .. } => d.z + max_slope * d.x.hypot(d.y),
        _ => f64::NAN,
    };
    // the range before which the ray is certainly above the floor, from the gap at `t`
    let safe_until = |t: f64, gap: f64| {
        if rate.is_nan() {
            t
        } else if rate <= 0.0 {
            f64::INFINITY
        } else {
            t + 0.999 * gap / rate - 1e-9
        }
    };
    let b0 = below(0.0);
    if b0 >= 0.0 {
        return Some(0.0);
    }
    let mut safe = safe_until(0.0, -b0);
    let step = 0.02;
    let mut t0 = 0.0;
    let mut t = step;
    while t < MAX_RANGE_M {
        let b = if t < safe { -1.0 } else { below(t) };
        if b < 0.0 && t >= safe {
            safe = safe_until(t, -b);
        }
        if b >= 0.0 {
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
    ray_walls_within(world, o, d, f64::INFINITY, None)
}

/// [`ray_walls`] for hits nearer than `t_max`. `reach`: the planes by their horizontal
/// distance from `o`, nearest first ([`wall_reach`]); the planes farther than `t_max` or than
/// a hit already found are not solved, since a unit ray travels at least as far as it moves
/// horizontally.
fn ray_walls_within(
    world: &World,
    o: &Vec3,
    d: &Vec3,
    t_max: f64,
    reach: Option<&[(f64, usize)]>,
) -> Option<(f64, usize)> {
    let planes = &world.walls.planes;
    let mut best: Option<(f64, usize)> = None;
    let mut bound = t_max;
    let mut test = |i: usize, bound: &mut f64| {
        let w = &planes[i];
        let (wn, we) = (w.b[0] - w.a[0], w.b[1] - w.a[1]);
        // solve o.xy + t d.xy = a + s (b - a)
        let det = d.x * (-we) - d.y * (-wn);
        if det.abs() < 1e-12 {
            return;
        }
        let (rx, ry) = (w.a[0] - o.x, w.a[1] - o.y);
        let t = (rx * (-we) - ry * (-wn)) / det;
        if !(t > 1e-9 && t < *bound) {
            return;
        }
        let s = (d.x * ry - d.y * rx) / det;
        if (0.0..=1.0).contains(&s) {
            best = Some((t, i));
            *bound = t;
        }
    };
    match reach {
        Some(order) => {
            for &(r, i) in order {
                if r > bound + 1e-9 {
                    break;
                }
                test(i, &mut bound);
            }
        }
        None => (0..planes.len()).for_each(|i| test(i, &mut bound)),
    }
    best
}

/// The wall planes by their horizontal distance from `o`, nearest first: (distance, index),
/// for [`ray_walls_within`].
fn wall_reach(world: &World, o: &Vec3) -> Vec<(f64, usize)> {
    let mut order: Vec<(f64, usize)> = world
        .walls
        .planes
        .iter()
        .enumerate()
        .map(|(i, w)| {
            let (dn, de) = (w.b[0] - w.a[0], w.b[1] - w.a[1]);
            let t = (((o.x - w.a[0]) * dn + (o.y - w.a[1]) * de) / (dn * dn + de * de)).clamp(0.0, 1.0);
            ((o.x - w.a[0] - t * dn).hypot(o.y - w.a[1] - t * de), i)
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    order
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
    if let Some((t, ..)) = first_object(world, o, d) {
        best = Some(best.map_or(t, |x: f64| x.min(t)));
    }
    if let Some(t) = ray_ceiling(world, o, d) {
        best = Some(best.map_or(t, |x: f64| x.min(t)));
    }
    best
}

/// The class of the first surface along a unit ray (a reference for the class mask: every
/// object tested, no bounding boxes); the water and the surface are background.
pub fn first_hit_class(world: &World, o: &Vec3, d: &Vec3) -> u8 {
    let mut rope = (f64::INFINITY, 0);
    let line = &world.caveline;
    for i in 0..line.n_segments() {
        let (a, b) = line.segment(i);
        if let Some(t) = ray_capsule(o, d, &Vec3::new(a[0], a[1], a[2]), &Vec3::new(b[0], b[1], b[2]), line.radius_m) {
            if t < rope.0 {
                rope = (t, i as u32);
            }
        }
    }
    let obj = first_object(world, o, d).unwrap_or((f64::INFINITY, u32::MAX, 0));
    let (hit, t) = primary(world, o, d, rope, obj, None);
    surface(world, hit, &(o + d * t)).class_id
}

/// The nearest scene object along a unit ray, every object tested: (range, object index,
/// segment).
fn first_object(world: &World, o: &Vec3, d: &Vec3) -> Option<(f64, u32, u32)> {
    let sc = world.scene.as_ref()?;
    let mut best: Option<(f64, u32, u32)> = None;
    for (k, st) in sc.strands.iter().enumerate() {
        for i in 0..st.line.n_segments() {
            let (a, b) = st.line.segment(i);
            let (a, b) = (Vec3::new(a[0], a[1], a[2]), Vec3::new(b[0], b[1], b[2]));
            if let Some(t) = ray_capsule(o, d, &a, &b, st.line.seg_radius(i)) {
                if best.is_none_or(|(bt, ..)| t < bt) {
                    best = Some((t, k as u32, i as u32));
                }
            }
        }
    }
    for (k, m) in sc.markers.iter().enumerate() {
        if let Some(t) = ray_marker(m, o, d) {
            if best.is_none_or(|(bt, ..)| t < bt) {
                best = Some((t, (sc.strands.len() + k) as u32, 0));
            }
        }
    }
    best
}

/// Range along a unit ray to a flat marker.
fn ray_marker(m: &crate::scene::Marker, o: &Vec3, d: &Vec3) -> Option<f64> {
    if d.z.abs() < 1e-12 {
        return None;
    }
    let t = (m.centre_ned_m[2] - o.z) / d.z;
    if t <= 0.0 {
        return None;
    }
    let p = o + d * t;
    m.contains(p.x, p.y).then_some(t)
}

/// Range along a unit ray to the ceiling.
fn ray_ceiling(world: &World, o: &Vec3, d: &Vec3) -> Option<f64> {
    let c = world.scene.as_ref()?.spec.ceiling_depth_m?;
    if d.z >= -1e-12 {
        return None;
    }
    let t = (c - o.z) / d.z;
    (t > 0.0 && t < MAX_RANGE_M).then_some(t)
}

/// A rope capsule's (or a scene object's) image-space bounding box and its end points (NED).
struct RopeBox {
    a: Vec3,
    b: Vec3,
    u0: usize,
    u1: usize,
    v0: usize,
    v1: usize,
    /// Scene objects: the object (strand or marker) index.
    tag: u32,
    /// The capsule's segment of its line (0 for a marker).
    seg: u32,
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

/// Each rope capsule's image-space bounding box (its part in front of the lens).
fn rope_boxes(world: &World, cam: &Pinhole, pose: &CameraPose) -> Vec<RopeBox> {
    capsule_boxes(&world.caveline, cam, pose, 0)
}

/// Every scene object's image-space bounding boxes: strands' capsules and markers.
fn object_boxes(world: &World, cam: &Pinhole, pose: &CameraPose) -> Vec<RopeBox> {
    let Some(sc) = world.scene.as_ref() else { return Vec::new() };
    let mut boxes = Vec::new();
    for (k, st) in sc.strands.iter().enumerate() {
        boxes.extend(capsule_boxes(&st.line, cam, pose, k as u32));
    }
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let ned_to_opt = pose.rot_opt_to_ned.transpose();
    for (k, m) in sc.markers.iter().enumerate() {
        let corners = m.bounds_ned_m().map(|c| ned_to_opt * (Vec3::new(c[0], c[1], c[2]) - pose.pos_ned_m));
        let tag = (sc.strands.len() + k) as u32;
        let c = Vec3::from(m.centre_ned_m);
        if corners.iter().all(|q| q.z < 0.02) {
            continue;
        }
        let (u0, u1, v0, v1) = if corners.iter().any(|q| q.z < 0.02) {
            (0, w, 0, h) // straddling the lens plane: test the whole image
        } else {
            let uv: Vec<(f64, f64)> = corners.iter().filter_map(|q| cam.project(q)).collect();
            let umin = uv.iter().map(|x| x.0).fold(f64::INFINITY, f64::min) - 2.0;
            let umax = uv.iter().map(|x| x.0).fold(f64::NEG_INFINITY, f64::max) + 2.0;
            let vmin = uv.iter().map(|x| x.1).fold(f64::INFINITY, f64::min) - 2.0;
            let vmax = uv.iter().map(|x| x.1).fold(f64::NEG_INFINITY, f64::max) + 2.0;
            (
                umin.floor().max(0.0) as usize,
                (umax.ceil().max(0.0) as usize).min(w),
                vmin.floor().max(0.0) as usize,
                (vmax.ceil().max(0.0) as usize).min(h),
            )
        };
        if u0 < u1 && v0 < v1 {
            boxes.push(RopeBox { a: c, b: c, u0, u1, v0, v1, tag, seg: 0 });
        }
    }
    boxes
}

/// The bounding boxes of a capsule chain's capsules, each tagged `tag`.
fn capsule_boxes(line: &crate::world::Caveline, cam: &Pinhole, pose: &CameraPose, tag: u32) -> Vec<RopeBox> {
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let o = pose.pos_ned_m;
    let ned_to_opt = pose.rot_opt_to_ned.transpose();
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
            boxes.push(RopeBox { a, b, u0, u1, v0, v1, tag, seg: i as u32 });
        }
    }
    boxes
}

/// The unit NED rays through the pixel centres of row `v`, columns `u0..u1` (index 0 is
/// column `u0`): computed once a row and shared by the rope, object and surface tests.
fn row_rays(cam: &Pinhole, pose: &CameraPose, v: usize, u0: usize, u1: usize) -> Vec<Vec3> {
    let r = pose.rot_opt_to_ned;
    (u0..u1).map(|u| (r * cam.ray(u as f64 + 0.5, v as f64 + 0.5)).normalize()).collect()
}

/// `f(box, its slot in out, the column's ray)` for the pixels of row `v` inside each box that
/// covers the row, box by box; `out` has a slot per column from 0, `rays` is the row's
/// [`row_rays`] from column `u0`, and both cover every box.
#[inline]
fn for_box_pixels<T>(
    boxes: &[RopeBox],
    v: usize,
    rays: &[Vec3],
    u0: usize,
    out: &mut [T],
    mut f: impl FnMut(&RopeBox, &mut T, &Vec3),
) {
    for bx in boxes.iter().filter(|bx| (bx.v0..bx.v1).contains(&v)) {
        let end = bx.u1.min(out.len());
        for (slot, d) in out[bx.u0..end].iter_mut().zip(&rays[bx.u0 - u0..end - u0]) {
            f(bx, slot, d);
        }
    }
}

/// Range to the rope along each pixel ray of row `v` (infinity where it misses) and the
/// segment hit; `rays` and `u0` as for [`for_box_pixels`].
fn rope_row(
    world: &World,
    pose: &CameraPose,
    boxes: &[RopeBox],
    v: usize,
    rays: &[Vec3],
    u0: usize,
) -> Vec<(f64, u32)> {
    let o = pose.pos_ned_m;
    let rad = world.caveline.radius_m;
    let mut rope_t = vec![(f64::INFINITY, 0); u0 + rays.len()];
    for_box_pixels(boxes, v, rays, u0, &mut rope_t, |bx, slot, d| {
        if let Some(t) = ray_capsule(&o, d, &bx.a, &bx.b, rad) {
            if t < slot.0 {
                *slot = (t, bx.seg);
            }
        }
    });
    rope_t
}

/// Range, object index and segment of the nearest scene object along each pixel ray of row
/// `v` (infinity and `u32::MAX` where it misses); `rays` and `u0` as for [`for_box_pixels`].
fn object_row(
    world: &World,
    pose: &CameraPose,
    boxes: &[RopeBox],
    v: usize,
    rays: &[Vec3],
    u0: usize,
) -> Vec<(f64, u32, u32)> {
    let mut out = vec![(f64::INFINITY, u32::MAX, 0); u0 + rays.len()];
    let Some(sc) = world.scene.as_ref() else { return out };
    let o = pose.pos_ned_m;
    let ns = sc.strands.len();
    for_box_pixels(boxes, v, rays, u0, &mut out, |bx, slot, d| {
        let k = bx.tag as usize;
        let t = if k < ns {
            ray_capsule(&o, d, &bx.a, &bx.b, sc.strands[k].line.seg_radius(bx.seg as usize))
        } else {
            ray_marker(&sc.markers[k - ns], &o, d)
        };
        if let Some(t) = t {
            if t < slot.0 {
                *slot = (t, bx.tag, bx.seg);
            }
        }
    });
    out
}

/// The nearest of floor, walls, water surface (or ceiling), rope (at `rope_t`) and scene
/// objects (at `obj.0`) along the unit ray `d`.
/// `wall_reach_m`: [`wall_reach`] of `o`, when many rays from `o` are traced.
fn primary(
    world: &World,
    o: &Vec3,
    d: &Vec3,
    rope: (f64, u32),
    obj: (f64, u32, u32),
    wall_reach_m: Option<&[(f64, usize)]>,
) -> (Hit, f64) {
    let mut best_t = MAX_RANGE_M;
    let mut hit = Hit::None;
    if let Some(t) = ray_floor(world, o, d) {
        if t < best_t {
            best_t = t;
            hit = Hit::Floor;
        }
    }
    if let Some((t, i)) = ray_walls_within(world, o, d, best_t, wall_reach_m) {
        if t < best_t {
            best_t = t;
            hit = Hit::Wall(i);
        }
    }
    if let Some(t) = ray_ceiling(world, o, d) {
        if t < best_t {
            best_t = t;
            hit = Hit::Ceiling;
        }
    } else if d.z < -1e-12 {
        let t = -o.z / d.z;
        if t > 0.0 && t < best_t {
            best_t = t;
            hit = Hit::Surface;
        }
    }
    if rope.0 <= best_t {
        best_t = rope.0;
        let p = o + d * best_t;
        hit = Hit::Rope([p.x, p.y, p.z], rope.1);
    }
    if obj.0 < best_t {
        best_t = obj.0;
        hit = Hit::Object(obj.1, obj.2);
    }
    (hit, best_t)
}

/// The floor's colour at `p`: its base colour, darker in the grout of a tile grid.
fn floor_base(p: &Vec3, floor_rgb: [u8; 3], tile_m: f64) -> [u8; 3] {
    if tile_m > 0.0 {
        crate::scene::tiles_grout(p.x, p.y, floor_rgb, tile_m)
    } else {
        floor_rgb
    }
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

/// Where the vehicle is and where the camera sits on it: what the physical model needs to
/// place the vehicle's lights and to move the camera during the exposure.
#[derive(Debug, Clone, Copy)]
pub struct BodyView {
    /// Body origin, NED m.
    pub body_pos_ned_m: Vec3,
    /// Rotation body (FRD) -> NED.
    pub r_nb: Mat3,
    /// Optical centre in body FRD, m.
    pub cam_pos_body_m: Vec3,
    /// Rotation optical -> body.
    pub rot_opt_to_body: Mat3,
}

impl BodyView {
    /// The down camera at `mount` on a body at `body_ned_m` with attitude `att`.
    pub fn down(mount: &crate::sensors::CameraParams, body_ned_m: Vec3, att: cavepi_core::frames::Euler) -> Self {
        BodyView {
            body_pos_ned_m: body_ned_m,
            r_nb: att.rot_body_to_ned(),
            cam_pos_body_m: Vec3::from(mount.pos_body_m),
            rot_opt_to_body: cavepi_core::frames::rot_down_optical_to_body(),
        }
    }

    /// The body that carries `pose` as its down camera at the default mount
    /// ([`crate::sensors::CameraParams::default`]): the camera pose is kept exactly.
    pub fn from_down_camera(pose: &CameraPose) -> Self {
        let rot_opt_to_body = cavepi_core::frames::rot_down_optical_to_body();
        let r_nb = pose.rot_opt_to_ned * rot_opt_to_body.transpose();
        let cam_pos_body_m = Vec3::from(crate::sensors::CameraParams::default().pos_body_m);
        BodyView { body_pos_ned_m: pose.pos_ned_m - r_nb * cam_pos_body_m, r_nb, cam_pos_body_m, rot_opt_to_body }
    }

    /// The camera's pose.
    pub fn camera_pose(&self) -> CameraPose {
        CameraPose {
            pos_ned_m: self.body_pos_ned_m + self.r_nb * self.cam_pos_body_m,
            rot_opt_to_ned: self.r_nb * self.rot_opt_to_body,
        }
    }

    /// This view `tau_s` later, moving at `m`.
    fn moved(&self, m: &Motion, tau_s: f64) -> Self {
        let rot = nalgebra::Rotation3::new(Vec3::from(m.rates_body_rps) * tau_s).into_inner();
        BodyView {
            body_pos_ned_m: self.body_pos_ned_m + Vec3::from(m.vel_ned_mps) * tau_s,
            r_nb: self.r_nb * rot,
            ..*self
        }
    }
}

/// The vehicle's motion during an exposure (for motion blur).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Motion {
    /// Velocity of the body origin, NED m/s.
    pub vel_ned_mps: [f64; 3],
    /// Body rates (roll, pitch, yaw rate about FRD), rad/s.
    pub rates_body_rps: [f64; 3],
}

/// Cells of the spotlight-backscatter table across the image's larger side.
const SCATTER_CELLS: usize = 24;
/// Marine snow is drawn out to this range from the camera, m.
const SNOW_RANGE_M: f64 = 2.0;
/// Particles nearer the lens than this are not drawn, m.
const SNOW_NEAR_M: f64 = 0.15;
/// Opacity of a particle that covers a whole pixel (flocs are translucent).
const SNOW_OPACITY: f64 = 0.7;
/// At most this many particles a frame.
const SNOW_MAX: usize = 20_000;
/// Seed stream of the particles (rows use streams 0 .. height).
const SNOW_STREAM: u64 = 0x736e_6f77_0000_0000;

/// Largest side of a light's shadow map, px.
const SHADOW_MAP_MAX_PX: u32 = 1024;
/// Shadow-map texels per camera pixel, in angle (1.5: a shadow edge is finer than a pixel).
const SHADOW_TEXELS_PER_PX: f64 = 1.0;
/// The widest cone a shadow map covers (half-angle); a wider light is lit beyond it unshadowed.
const SHADOW_MAX_HALF_DEG: f64 = 75.0;

/// What one light sees of the rope, the strands and the markers: the range to the nearest of
/// them along each ray of a pinhole on the light's axis that covers its cone. A point is in
/// that light's shadow when something is nearer the light along its ray (Williams' shadow map;
/// the floor, walls and ceiling cast none, so the rope's shadow is on the bed as a second,
/// dark line beside it). Only the terrain receives them.
struct ShadowMap {
    cam: Pinhole,
    pose: CameraPose,
    /// The window of the map that holds casters: first column and row, width and height (px);
    /// outside it nothing is near the light.
    win: [usize; 4],
    /// Range to the nearest caster per texel of the window, row-major (empty: no caster).
    range_m: Vec<f32>,
    /// Per tile of [`SHADOW_TILE_PX`]^2 texels of the window, the least range of its texels
    /// and of the next column and row (the four texels a lookup filters may cross a tile's
    /// edge): a point nearer the light than that is lit without reading the texels.
    tile_min_m: Vec<f32>,
}

/// Side of a shadow map's tiles, texels.
const SHADOW_TILE_PX: usize = 8;

impl ShadowMap {
    /// The map of a light at `pos` (NED) along `axis` with cone half-angle `half_rad`, at a
    /// resolution matched to the viewing camera `view_cam`'s.
    fn new(world: &World, view_cam: &Pinhole, pos: Vec3, axis: Vec3, half_rad: f64) -> Self {
        use rayon::prelude::*;
        let half = half_rad.min(SHADOW_MAX_HALF_DEG.to_radians());
        let px_rad = 2.0 * (0.5 * view_cam.width_px as f64 / view_cam.fx_px).atan() / view_cam.width_px as f64;
        let side = ((SHADOW_TEXELS_PER_PX * 2.0 * half / px_rad).ceil() as u32).clamp(64, SHADOW_MAP_MAX_PX);
        let cam = Pinhole::from_hfov(side, side, 2.0 * half);
        // optical z on the axis; x and y complete a right-handed frame
        let z = axis.normalize();
        let helper = if z.x.abs() < 0.9 { Vec3::x() } else { Vec3::y() };
        let x = helper.cross(&z).normalize();
        let y = z.cross(&x);
        let pose = CameraPose { pos_ned_m: pos, rot_opt_to_ned: Mat3::from_columns(&[x, y, z]) };
        let (boxes, objs) = (rope_boxes(world, &cam, &pose), object_boxes(world, &cam, &pose));
        let all = || boxes.iter().chain(&objs);
        let (u0, v0) = (all().map(|b| b.u0).min().unwrap_or(0), all().map(|b| b.v0).min().unwrap_or(0));
        let (u1, v1) = (all().map(|b| b.u1).max().unwrap_or(0), all().map(|b| b.v1).max().unwrap_or(0));
        let (w, h) = (u1.saturating_sub(u0), v1.saturating_sub(v0));
        let t = SHADOW_TILE_PX;
        let tw = w.div_ceil(t);
        let mut range_m = vec![f32::INFINITY; w * h];
        // per row, the least range of each tile's columns and the next one
        let mut row_min = vec![f32::INFINITY; tw * h];
        if w > 0 {
            range_m.par_chunks_mut(w).zip(row_min.par_chunks_mut(tw)).enumerate().for_each(|(j, (row, mins))| {
                // the rays of this row's boxes' columns only (the window is every row's)
                let v = v0 + j;
                let on_row = || all().filter(|b| (b.v0..b.v1).contains(&v));
                let a = on_row().map(|b| b.u0).min().unwrap_or(u1);
                let b = on_row().map(|b| b.u1).max().unwrap_or(u1);
                let rays = row_rays(&cam, &pose, v, a, b);
                let rope = rope_row(world, &pose, &boxes, v, &rays, a);
                let obj = object_row(world, &pose, &objs, v, &rays, a);
                let t_at = |u: usize| {
                    rope.get(u).map_or(f64::INFINITY, |r| r.0).min(obj.get(u).map_or(f64::INFINITY, |o| o.0))
                };
                for (i, r) in row.iter_mut().enumerate() {
                    *r = t_at(u0 + i) as f32;
                }
                for (ti, m) in mins.iter_mut().enumerate() {
                    *m = row[ti * t..(ti * t + t + 1).min(w)].iter().fold(f32::INFINITY, |a, &b| a.min(b));
                }
            });
        }
        let th = h.div_ceil(t);
        let mut tile_min_m = vec![f32::INFINITY; tw * th];
        for (k, m) in tile_min_m.iter_mut().enumerate() {
            let (ti, tj) = (k % tw, k / tw);
            *m = (tj * t..(tj * t + t + 1).min(h)).map(|j| row_min[j * tw + ti]).fold(f32::INFINITY, f32::min);
        }
        ShadowMap { cam, pose, win: [u0, v0, w, h], range_m, tile_min_m }
    }

    /// How much of the light reaches `p` (NED), 0 to 1: the four nearest shadow-map texels'
    /// tests, weighted bilinearly (percentage-closer filtering, so shadow edges are not
    /// staircases). A test allows 1 cm plus one and a half texels of depth, so a surface does
    /// not shadow itself.
    fn lit(&self, p: &Vec3) -> f64 {
        if self.range_m.is_empty() {
            return 1.0;
        }
        let q = self.pose.rot_opt_to_ned.transpose() * (p - self.pose.pos_ned_m);
        let Some((u, v)) = self.cam.project(&q) else { return 1.0 };
        let n = self.cam.width_px as usize;
        let (x, y) = (u - 0.5, v - 0.5);
        if !(0.0..(n - 1) as f64).contains(&x) || !(0.0..(n - 1) as f64).contains(&y) {
            return 1.0;
        }
        let (i, j) = (x as usize, y as usize);
        let [u0, v0, w, h] = self.win;
        // the four texels lie outside the window: nothing there
        if i + 1 < u0 || j + 1 < v0 || i >= u0 + w || j >= v0 + h {
            return 1.0;
        }
        let reach = q.norm() - (0.01 + 1.5 * q.z / self.cam.fx_px);
        if i >= u0 && j >= v0 {
            let t = SHADOW_TILE_PX;
            if self.tile_min_m[((j - v0) / t) * w.div_ceil(t) + (i - u0) / t] as f64 >= reach {
                return 1.0;
            }
        }
        let (fx, fy) = (x - i as f64, y - j as f64);
        let test = |i: usize, j: usize| {
            let inside = (u0..u0 + w).contains(&i) && (v0..v0 + h).contains(&j);
            if !inside || (self.range_m[(j - v0) * w + i - u0] as f64) >= reach {
                1.0
            } else {
                0.0
            }
        };
        (1.0 - fy) * ((1.0 - fx) * test(i, j) + fx * test(i + 1, j))
            + fy * ((1.0 - fx) * test(i, j + 1) + fx * test(i + 1, j + 1))
    }
}

/// One exposure's radiance (scene units), range to the primary hit and the rope mask.
struct Radiance {
    rgb: Vec<[f32; 3]>,
    range_m: Vec<f32>,
    mask: GrayImage,
    classes: GrayImage,
}

/// The physical model's radiance at the camera for every pixel (docs/rendering.md), on the
/// same exact geometry as [`render`]: the mask is the set of pixels whose primary ray hits
/// the rope.
fn radiance(world: &World, cam: &Pinhole, view: &BodyView, optics: &crate::optics::Optics) -> Radiance {
    use rayon::prelude::*;
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let pose = view.camera_pose();
    let (o, r) = (pose.pos_ned_m, pose.rot_opt_to_ned);
    let lit = optics.lit(&view.body_pos_ned_m, &view.r_nb, &o);
    let shadows: Vec<ShadowMap> = if optics.shadows {
        lit.lamps().into_iter().map(|(p, axis, half)| ShadowMap::new(world, cam, p, axis, half)).collect()
    } else {
        Vec::new()
    };
    let lit_by = |j: usize, p: &Vec3| shadows.get(j).map_or(1.0, |m| m.lit(p));
    let step = w.max(h).div_ceil(SCATTER_CELLS).max(2);
    let scatter = crate::optics::ScatterTable::new(&lit, w, h, step, |u, v| (r * cam.ray(u, v)).normalize());
    let boxes = rope_boxes(world, cam, &pose);
    let reach = wall_reach(world, &pose.pos_ned_m);
    let objs = object_boxes(world, cam, &pose);
    let albedo = |c: [f64; 3]| [c[0] / 255.0, c[1] / 255.0, c[2] / 255.0];
    let sky = [0.8 * optics.daylight, 0.9 * optics.daylight, 0.95 * optics.daylight];
    let mut rgb = vec![[0f32; 3]; w * h];
    let mut range_m = vec![0f32; w * h];
    let mut mask = GrayImage::new(cam.width_px, cam.height_px);
    let mut classes = GrayImage::new(cam.width_px, cam.height_px);
    rgb.par_chunks_mut(w)
        .zip(range_m.par_chunks_mut(w))
        .zip(mask.data.par_chunks_mut(w))
        .zip(classes.data.par_chunks_mut(w))
        .enumerate()
        .for_each(|(v, (((rgb_row, range_row), mask_row), class_row))| {
            let rays = row_rays(cam, &pose, v, 0, w);
            let rope_t = rope_row(world, &pose, &boxes, v, &rays, 0);
            let obj = object_row(world, &pose, &objs, v, &rays, 0);
            for (u, &d) in rays.iter().enumerate() {
                let (uc, vc) = (u as f64 + 0.5, v as f64 + 0.5);
                let (hit, t) = primary(world, &o, &d, rope_t[u], obj[u], Some(&reach));
                let p = o + d * t;
                // a surface's normal, turned towards the camera
                let facing = |n: Vec3| if n.dot(&d) > 0.0 { -n } else { n };
                let (l, t_scatter) = match hit {
                    Hit::None => (lit.emitter([0.0; 3], f64::INFINITY), f64::INFINITY),
                    Hit::Surface => (lit.emitter(sky, t), t),
                    _ => {
                        let sf = surface(world, hit, &p);
                        class_row[u] = sf.class_id;
                        let n = match hit {
                            Hit::Rope(..) => {
                                mask_row[u] = 255;
                                sf.normal
                            }
                            _ => facing(sf.normal),
                        };
                        // the terrain receives shadows; the thin objects that cast them do not
                        // (a shadow map cannot resolve a rope's own terminator)
                        let l = match hit {
                            Hit::Rope(..) | Hit::Object(..) => lit.surface(albedo(sf.rgb), &p, &n, t),
                            _ => lit.surface_shadowed(albedo(sf.rgb), &p, &n, t, lit_by),
                        };
                        (l, t)
                    }
                };
                let s = scatter.lookup(uc, vc, t_scatter);
                rgb_row[u] = [(l[0] + s[0]) as f32, (l[1] + s[1]) as f32, (l[2] + s[2]) as f32];
                range_row[u] = t as f32;
            }
        });
    Radiance { rgb, range_m, mask, classes }
}

/// Marine snow: particles uniform in the camera's viewing pyramid out to [`SNOW_RANGE_M`],
/// drawn from `seed` (fixed in NED for the whole exposure), in NED.
fn snow_particles(cam: &Pinhole, pose: &CameraPose, optics: &crate::optics::Optics, seed: u64) -> Vec<Vec3> {
    let (tx, ty) = (cam.width_px as f64 / cam.fx_px, cam.height_px as f64 / cam.fy_px);
    let volume_m3 = SNOW_RANGE_M.powi(3) * tx * ty / 3.0;
    let n = ((optics.snow_per_m3 * volume_m3).round() as usize).min(SNOW_MAX);
    let mut g = Rng::new(seed, SNOW_STREAM);
    (0..n)
        .map(|_| {
            // z ~ R u^(1/3) is uniform in the pyramid's volume
            let z = SNOW_RANGE_M * g.uniform().cbrt();
            let x = (g.uniform() - 0.5) * tx * z;
            let y = (g.uniform() - 0.5) * ty * z;
            pose.pos_ned_m + pose.rot_opt_to_ned * Vec3::new(x, y, z)
        })
        .collect()
}

/// Draws the particles into one exposure's radiance: each a small lit translucent floc
/// (albedo 0.8, opacity [`SNOW_OPACITY`]) covering a disc of its projected radius, behind
/// nothing nearer on its pixel.
/// `snow`: each particle with the irradiance on it (computed once per exposure).
fn draw_snow(
    rgb: &mut [[f32; 3]],
    range_m: &[f32],
    cam: &Pinhole,
    view: &BodyView,
    optics: &crate::optics::Optics,
    snow: &[(Vec3, [f64; 3])],
    layers: usize,
) {
    // the opacity of one of `layers` coincident copies whose stack has the particle's opacity
    let opacity = if layers == 1 { SNOW_OPACITY } else { 1.0 - (1.0 - SNOW_OPACITY).powf(1.0 / layers as f64) };
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let pose = view.camera_pose();
    let lit = optics.lit(&view.body_pos_ned_m, &view.r_nb, &pose.pos_ned_m);
    let ned_to_opt = pose.rot_opt_to_ned.transpose();
    for (q, e) in snow {
        let po = ned_to_opt * (q - pose.pos_ned_m);
        // nearer than this a particle is far out of focus: a faint blur, left out
        if po.z < SNOW_NEAR_M {
            continue;
        }
        let Some((uc, vc)) = cam.project(&po) else { continue };
        let dist = po.norm();
        let r_px = optics.snow_radius_m * cam.fx_px / po.z;
        let lp: [f64; 3] =
            std::array::from_fn(|c| 0.5 * 0.8 * e[c] * (-optics.beta_d_per_m[c] * dist).exp() + lit.veil(c, dist));
        // sub-pixel particles spread their area over the pixel they fall on
        let (peak, reach) =
            if r_px < 0.5 { (opacity * (std::f64::consts::PI * r_px * r_px).min(1.0), 0.0) } else { (opacity, r_px) };
        let (u0, u1) = ((uc - reach - 0.5).floor().max(0.0) as usize, ((uc + reach + 0.5).ceil() as usize).min(w));
        let (v0, v1) = ((vc - reach - 0.5).floor().max(0.0) as usize, ((vc + reach + 0.5).ceil() as usize).min(h));
        for v in v0..v1 {
            for u in u0..u1 {
                let k = v * w + u;
                if (range_m[k] as f64) < dist {
                    continue;
                }
                let dd = (u as f64 + 0.5 - uc).hypot(v as f64 + 0.5 - vc);
                let a = if reach == 0.0 { peak } else { peak * (r_px + 0.5 - dd).clamp(0.0, 1.0) };
                if a <= 0.0 {
                    continue;
                }
                for (x, l) in rgb[k].iter_mut().zip(&lp) {
                    *x = ((1.0 - a) * *x as f64 + a * l) as f32;
                }
            }
        }
    }
}

/// Motion blur from one rendered instant (a velocity-buffer blur: Rosado, "Motion blur as a
/// post-processing effect", GPU Gems 3, ch. 27, 2007). Each pixel's scene point (its ray out
/// to the range of its primary hit; a direction for open water) is projected into the camera
/// at every instant of `views`; the point seen through the pixel at an instant is taken to be
/// the one the pixel's own displacement, reversed, lands on in the middle frame `view`, and the
/// pixel is the mean of the radiance there (bilinear). Exact for the static scene where the
/// displacement varies smoothly; at a depth edge (the rope over the floor) it uses the nearer
/// side's displacement, a fraction of a pixel off at the twin's speeds. Lighting is carried
/// with the scene although the lamps move with the camera: the lit ellipse is smooth, so
/// blurring it changes little.
fn blur_along_motion(rad: &Radiance, cam: &Pinhole, view: &BodyView, views: &[BodyView]) -> Vec<[f32; 3]> {
    use rayon::prelude::*;
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let pose = view.camera_pose();
    // a point at range t along the middle frame's optical ray x (unit) is at c_k + t M_k x in
    // instant k's optical frame
    let to_instant: Vec<(Vec3, Mat3)> = views
        .iter()
        .map(|v| {
            let pk = v.camera_pose();
            let back = pk.rot_opt_to_ned.transpose();
            (back * (pose.pos_ned_m - pk.pos_ned_m), back * pose.rot_opt_to_ned)
        })
        .collect();
    let src = &rad.rgb;
    // bilinear radiance at pixel coordinates (x, y), clamped to the frame
    let sample = |x: f64, y: f64| -> [f32; 3] {
        let (x, y) = ((x - 0.5).clamp(0.0, (w - 1) as f64), (y - 0.5).clamp(0.0, (h - 1) as f64));
        let (i, j) = ((x as usize).min(w.saturating_sub(2)), (y as usize).min(h.saturating_sub(2)));
        let (fx, fy) = ((x - i as f64) as f32, (y - j as f64) as f32);
        let (i1, j1) = ((i + 1).min(w - 1), (j + 1).min(h - 1));
        let (a, b, c, d) = (src[j * w + i], src[j * w + i1], src[j1 * w + i], src[j1 * w + i1]);
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bot = c[k] + (d[k] - c[k]) * fx;
            top + (bot - top) * fy
        })
    };
    let inv = 1.0 / views.len() as f32;
    let mut out = vec![[0f32; 3]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, px) in row.iter_mut().enumerate() {
            let (uc, vc) = (u as f64 + 0.5, v as f64 + 0.5);
            let x = cam.ray(uc, vc).normalize();
            let t = rad.range_m[v * w + u] as f64;
            let mut acc = [0f32; 3];
            for (c, m) in &to_instant {
                let q = if t.is_finite() { c + m * (x * t) } else { m * x };
                let (su, sv) = match cam.project(&q) {
                    Some((xk, yk)) => (2.0 * uc - xk, 2.0 * vc - yk),
                    None => (uc, vc),
                };
                let s = sample(su, sv);
                (0..3).for_each(|c| acc[c] += s[c]);
            }
            *px = acc.map(|a| a * inv);
        }
    });
    out
}

/// Renders one frame with the physical underwater model (docs/rendering.md): per-channel
/// attenuation and backscatter, daylight fading with depth, the vehicle's spotlights,
/// marine snow, motion blur over `optics.blur_subframes` instants when `motion` is given
/// (from one rendered instant: [`blur_along_motion`]),
/// vignetting, exposure, gain, shot and read noise (from a generator seeded per row by
/// `(noise_seed, row)`; none without a seed). The rope mask is the primary-ray hit set at
/// the middle of the exposure (the pose `view`), whatever the blur. Deterministic for a
/// seed and independent of the number of threads.
pub fn render_physical(
    world: &World,
    cam: &Pinhole,
    view: &BodyView,
    optics: &crate::optics::Optics,
    motion: Option<&Motion>,
    noise_seed: Option<u64>,
) -> Render {
    use rayon::prelude::*;
    let w = cam.width_px as usize;
    // with lens distortion the scene is rendered through a pinhole wide enough for the lens's
    // field and resampled at the end; without, `pin` is `cam`
    let lens = (optics.distortion_k != [0.0; 2]).then(|| Lens::new(cam, optics.distortion_k));
    let pin = lens.as_ref().map_or(*cam, |l| l.pinhole);
    let cam = &pin;
    let snow: Vec<(Vec3, [f64; 3])> = match noise_seed {
        Some(s) if optics.snow_per_m3 > 0.0 => {
            let pose = view.camera_pose();
            let lit = optics.lit(&view.body_pos_ned_m, &view.r_nb, &pose.pos_ned_m);
            snow_particles(cam, &pose, optics, s).into_iter().map(|q| (q, lit.irradiance(&q, None))).collect()
        }
        _ => Vec::new(),
    };
    let n_sub = motion.map_or(1, |_| optics.blur_subframes.max(1) as usize);
    let mut rad = radiance(world, cam, view, optics);
    let rgb = match motion {
        Some(m) if n_sub > 1 => {
            let views: Vec<BodyView> = (0..n_sub)
                .map(|k| view.moved(m, optics.exposure_time_s * ((k as f64 + 0.5) / n_sub as f64 - 0.5)))
                .collect();
            let mut rgb = blur_along_motion(&rad, cam, view, &views);
            // each particle is drawn at every instant, at the opacity that n_sub layers of it
            // in one place add up to (so a still particle looks as without blur)
            for vk in &views {
                draw_snow(&mut rgb, &rad.range_m, cam, vk, optics, &snow, n_sub);
            }
            rgb
        }
        _ => {
            let mut rgb = std::mem::take(&mut rad.rgb);
            draw_snow(&mut rgb, &rad.range_m, cam, view, optics, &snow, 1);
            rgb
        }
    };
    let (mask, classes) = (rad.mask, rad.classes);
    let (rgb, mask, classes, cam) = match &lens {
        Some(l) => {
            let (rgb, mask, classes) = l.resample(&rgb, &mask, &classes);
            (rgb, mask, classes, &l.camera)
        }
        None => (rgb, mask, classes, cam),
    };
    // the sensor: vignetting, exposure, gain, shot and read noise, quantisation
    let mut image = RgbImage::new(cam.width_px, cam.height_px);
    let table = normal_table();
    image.data.par_chunks_mut(3 * w).zip(rgb.par_chunks(w)).enumerate().for_each(|(v, (img_row, rad_row))| {
        let mut rng = noise_seed.map(|s| Rng::new(s, v as u64));
        for u in 0..w {
            let ray = cam.ray(u as f64 + 0.5, v as f64 + 0.5);
            let cos_axis = 1.0 / ray.norm();
            // six standard normals a pixel (shot and read noise per channel) from 96 bits: each
            // 16-bit slice of a draw indexes the table
            let z: [f64; 6] = match rng.as_mut() {
                Some(g) => {
                    let (a, b) = (g.next_u64(), g.next_u64());
                    let at = |x: u64, k: u32| table[((x >> (16 * k)) & 0xffff) as usize];
                    [at(a, 3), at(a, 2), at(a, 1), at(a, 0), at(b, 3), at(b, 2)]
                }
                None => [0.0; 6],
            };
            let vig = crate::optics::vignetting(optics, cos_axis);
            for c in 0..3 {
                let l = rad_row[u][c] as f64;
                img_row[3 * u + c] = crate::optics::sensor_dn_vignetted(optics, l, vig, z[2 * c], z[2 * c + 1]);
            }
        }
    });
    Render { image, rope_mask: mask, class_mask: classes }
}

/// A distorting lens: the camera as asked for, the wider pinhole the scene is rendered
/// through, and where each output pixel's ray falls in that pinhole image.
struct Lens {
    camera: Pinhole,
    pinhole: Pinhole,
    /// Per output pixel, its pinhole-image position (px), `None` outside the lens's field.
    source_px: Vec<Option<(f64, f64)>>,
}

impl Lens {
    fn new(camera: &Pinhole, k: [f64; 2]) -> Lens {
        let (w, h) = (camera.width_px as usize, camera.height_px as usize);
        let norm = |u: f64, v: f64| [(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px];
        let undist: Vec<Option<[f64; 2]>> = (0..h)
            .flat_map(|v| (0..w).map(move |u| (u, v)))
            .map(|(u, v)| crate::optics::undistort(k, norm(u as f64 + 0.5, v as f64 + 0.5)))
            .collect();
        // the pinhole covers every undistorted ray (barrel: wider than the camera), one pixel
        // margin for bilinear sampling; same focal length, so a pixel keeps its size at the centre
        let (mut xmax, mut ymax) = (0f64, 0f64);
        for x in undist.iter().flatten() {
            (xmax, ymax) = (xmax.max(x[0].abs()), ymax.max(x[1].abs()));
        }
        let half_w = (xmax * camera.fx_px + 2.0).max(camera.cx_px).min(4.0 * w as f64);
        let half_h = (ymax * camera.fy_px + 2.0).max(camera.cy_px).min(4.0 * h as f64);
        let (pw, ph) = ((2.0 * half_w).ceil() as u32, (2.0 * half_h).ceil() as u32);
        let pinhole = Pinhole {
            width_px: pw,
            height_px: ph,
            fx_px: camera.fx_px,
            fy_px: camera.fy_px,
            cx_px: 0.5 * pw as f64,
            cy_px: 0.5 * ph as f64,
        };
        let source_px = undist
            .into_iter()
            .map(|x| x.map(|x| (pinhole.cx_px + pinhole.fx_px * x[0], pinhole.cy_px + pinhole.fy_px * x[1])))
            .collect();
        Lens { camera: *camera, pinhole, source_px }
    }

    /// The pinhole radiance and masks seen through the lens: radiance bilinear, masks from
    /// the nearest pinhole pixel; outside the lens's field black and background.
    fn resample(
        &self,
        rgb: &[[f32; 3]],
        mask: &GrayImage,
        classes: &GrayImage,
    ) -> (Vec<[f32; 3]>, GrayImage, GrayImage) {
        let (pw, ph) = (self.pinhole.width_px as usize, self.pinhole.height_px as usize);
        let mut out = vec![[0f32; 3]; self.source_px.len()];
        let mut m = GrayImage::new(self.camera.width_px, self.camera.height_px);
        let mut c = GrayImage::new(self.camera.width_px, self.camera.height_px);
        for (i, src) in self.source_px.iter().enumerate() {
            let Some((x, y)) = *src else { continue };
            let (xi, yi) = (x - 0.5, y - 0.5);
            if !(xi >= 0.0 && yi >= 0.0 && xi < (pw - 1) as f64 && yi < (ph - 1) as f64) {
                continue;
            }
            let (i0, j0) = (xi as usize, yi as usize);
            let (fx, fy) = ((xi - i0 as f64) as f32, (yi - j0 as f64) as f32);
            let at = |i: usize, j: usize| rgb[j * pw + i];
            let (a, b, cc, d) = (at(i0, j0), at(i0 + 1, j0), at(i0, j0 + 1), at(i0 + 1, j0 + 1));
            for ch in 0..3 {
                out[i][ch] = (1.0 - fy) * ((1.0 - fx) * a[ch] + fx * b[ch]) + fy * ((1.0 - fx) * cc[ch] + fx * d[ch]);
            }
            let (nu, nv) = ((x as usize).min(pw - 1), (y as usize).min(ph - 1));
            m.data[i] = mask.data[nv * pw + nu];
            c.data[i] = classes.data[nv * pw + nu];
        }
        (out, m, c)
    }
}

/// The outward normal of a capsule chain at a point `q` on its segment `i`.
fn segment_normal(line: &crate::world::Caveline, i: u32, q: &Vec3) -> Vec3 {
    let (a, b) = line.segment(i as usize);
    let (a, b) = (Vec3::new(a[0], a[1], a[2]), Vec3::new(b[0], b[1], b[2]));
    let ab = b - a;
    let t = ((q - a).dot(&ab) / ab.dot(&ab).max(1e-12)).clamp(0.0, 1.0);
    let c = a + ab * t;
    let dist = (q - c).norm();
    (q - c) / dist.max(1e-12)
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

    /// The velocity-buffer blur from one instant matches rendering every instant of the
    /// exposure and averaging them (the definition of motion blur): on a fast turn and glide
    /// over the rope during a long (0.2 s) exposure it is far nearer that reference than the
    /// still frame is.
    #[test]
    fn motion_blur_matches_the_mean_of_the_exposures_instants() {
        let mut world = World::load("spring-current").unwrap();
        let mut optics = world.optics.take().expect("spring-current has [optics]");
        optics.snow_per_m3 = 0.0;
        let cam = Pinhole::from_hfov(128, 96, 1.396);
        let p = world.caveline.point_at(2.0);
        let view = BodyView::down(
            &crate::sensors::CameraParams::default(),
            Vec3::new(p[0], p[1], world.spec.mission.target_depth_m),
            cavepi_core::frames::Euler::new(0.05, -0.03, 0.3),
        );
        let m = Motion { vel_ned_mps: [0.5, 0.2, 0.05], rates_body_rps: [0.1, -0.1, 0.8] };
        let n = 16;
        let views: Vec<BodyView> = (0..n).map(|k| view.moved(&m, 0.2 * ((k as f64 + 0.5) / n as f64 - 0.5))).collect();
        let mut reference = vec![[0f64; 3]; 128 * 96];
        for vk in &views {
            for (a, b) in reference.iter_mut().zip(radiance(&world, &cam, vk, &optics).rgb) {
                (0..3).for_each(|c| a[c] += b[c] as f64 / n as f64);
            }
        }
        let still = radiance(&world, &cam, &view, &optics);
        let blurred = blur_along_motion(&still, &cam, &view, &views);
        // compared after a 3 x 3 box filter: each instant point-samples the bed's texture, so
        // the two differ at the pixel scale by aliasing whatever the motion
        let (w, h) = (128usize, 96usize);
        let boxed = |x: &dyn Fn(usize) -> [f64; 3]| -> Vec<[f64; 3]> {
            let mut out = vec![[0f64; 3]; w * h];
            for v in 1..h - 1 {
                for u in 1..w - 1 {
                    for (dv, du) in (0..3).flat_map(|a| (0..3).map(move |b| (a, b))) {
                        let p = x((v + dv - 1) * w + u + du - 1);
                        (0..3).for_each(|c| out[v * w + u][c] += p[c] / 9.0);
                    }
                }
            }
            out
        };
        let reference = boxed(&|i| reference[i]);
        let err = |x: &[[f32; 3]]| {
            let x = boxed(&|i| x[i].map(f64::from));
            let e: f64 = x.iter().zip(&reference).map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).sum::<f64>()).sum();
            e / reference.iter().map(|b| b.iter().sum::<f64>()).sum::<f64>()
        };
        let (e_still, e_blur) = (err(&still.rgb), err(&blurred));
        assert!(e_still > 0.02, "the motion must blur visibly: still frame off by {e_still:.4}");
        // measured 0.25: the lamps move with the camera, so their ellipse should not smear
        assert!(e_blur < 0.35 * e_still, "blurred off by {e_blur:.4}, still by {e_still:.4}");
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

    /// The exact height-map intersection agrees with marching + bisection.
    #[test]
    fn heightmap_exact_agrees_with_the_march() {
        let world = world_with_line(
            "[[-3.0, 0.0], [3.0, 0.0]]",
            "[floor]\nkind = \"heightmap\"\norigin_m = [-1.0, -1.0]\ncell_m = 0.5\n\
             depths_m = [[2.0, 1.8, 2.1, 1.9], [1.7, 1.5, 1.9, 2.0], [2.2, 1.6, 1.4, 1.8], [1.9, 2.0, 1.7, 2.1]]",
        );
        let crate::world::Floor::Heightmap { origin, cell, depths, .. } = &world.floor else { panic!() };
        let mut rng = Rng::new(6, 0);
        let mut compared = 0;
        for _ in 0..2000 {
            let o = Vec3::new(5.0 * rng.uniform() - 2.5, 5.0 * rng.uniform() - 2.5, 0.2 + rng.uniform());
            let d = Vec3::new(rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.15).normalize();
            let (a, m) = (ray_heightmap(*origin, *cell, depths, &o, &d), ray_march(&world, &o, &d));
            if let (Some(a), Some(m)) = (a, m) {
                assert!((a - m).abs() < 1e-5, "exact {a} vs marched {m} for {o:?} {d:?}");
                compared += 1;
            } else if a.is_some() || m.is_some() {
                // the march steps 2 cm and may step over a grazing tip; nothing else differs
                let t = a.or(m).unwrap();
                let p = o + d * t;
                let grazing = (p.z - world.floor.depth_m(p.x, p.y)).abs() < 1e-6 && a.is_some();
                assert!(grazing, "exact {a:?} vs marched {m:?} for {o:?} {d:?}");
            }
        }
        assert!(compared > 1200, "{compared}");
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

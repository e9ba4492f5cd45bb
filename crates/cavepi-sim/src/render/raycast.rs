//! Exact ray intersections with the floor, walls, water surface, ceiling, rope capsules and
//! scene markers, and the nearest primary hit along a pixel ray.

use super::material::surface;
use crate::world::World;
use cavepi_core::frames::Vec3;

#[derive(Clone, Copy)]
pub(super) enum Hit {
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

const MAX_RANGE_M: f64 = 60.0;

/// Ray against a capsule of radius `r` from `a` to `b` (unit direction `d`). Returns `t`.
/// After Quilez's capsule intersection.
pub(super) fn ray_capsule(o: &Vec3, d: &Vec3, a: &Vec3, b: &Vec3, r: f64) -> Option<f64> {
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
pub(super) fn wall_reach(world: &World, o: &Vec3) -> Vec<(f64, usize)> {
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
pub(super) fn ray_marker(m: &crate::scene::Marker, o: &Vec3, d: &Vec3) -> Option<f64> {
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

/// The nearest of floor, walls, water surface (or ceiling), rope (at `rope_t`) and scene
/// objects (at `obj.0`) along the unit ray `d`.
/// `wall_reach_m`: [`wall_reach`] of `o`, when many rays from `o` are traced.
pub(super) fn primary(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::tests::world_with_line;
    use cavepi_core::rng::Rng;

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

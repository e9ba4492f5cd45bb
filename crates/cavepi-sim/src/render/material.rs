//! What a primary hit looks like: albedo, class id and surface normal of the floor, walls,
//! rope, ceiling and scene objects.

use super::raycast::Hit;
use crate::world::World;
use cavepi_core::frames::Vec3;

/// What a primary hit looks like: albedo (0..255 per channel), class id and the surface
/// normal (not turned towards the camera; NED).
pub(super) struct Surf {
    pub(super) rgb: [f64; 3],
    pub(super) class_id: u8,
    pub(super) normal: Vec3,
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
pub(super) fn surface(world: &World, hit: Hit, p: &Vec3) -> Surf {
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

/// The floor's colour at `p`: its base colour, darker in the grout of a tile grid.
fn floor_base(p: &Vec3, floor_rgb: [u8; 3], tile_m: f64) -> [u8; 3] {
    if tile_m > 0.0 {
        crate::scene::tiles_grout(p.x, p.y, floor_rgb, tile_m)
    } else {
        floor_rgb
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

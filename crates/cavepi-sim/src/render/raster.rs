//! Rope and scene-object rasterisation: each capsule's (and marker's) image-space bounding
//! box, the pixel rays of a row, and the ray tests of only the pixels inside the boxes.

use super::raycast::{ray_capsule, ray_marker};
use super::CameraPose;
use crate::world::World;
use cavepi_core::frames::{Pinhole, Vec3};

/// A rope capsule's (or a scene object's) image-space bounding box and its end points (NED).
pub(super) struct RopeBox {
    a: Vec3,
    b: Vec3,
    pub(super) u0: usize,
    pub(super) u1: usize,
    pub(super) v0: usize,
    pub(super) v1: usize,
    /// Scene objects: the object (strand or marker) index.
    tag: u32,
    /// The capsule's segment of its line (0 for a marker).
    seg: u32,
}

/// Each rope capsule's image-space bounding box (its part in front of the lens).
pub(super) fn rope_boxes(world: &World, cam: &Pinhole, pose: &CameraPose) -> Vec<RopeBox> {
    capsule_boxes(&world.caveline, cam, pose, 0)
}

/// Every scene object's image-space bounding boxes: strands' capsules and markers.
pub(super) fn object_boxes(world: &World, cam: &Pinhole, pose: &CameraPose) -> Vec<RopeBox> {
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
pub(super) fn row_rays(cam: &Pinhole, pose: &CameraPose, v: usize, u0: usize, u1: usize) -> Vec<Vec3> {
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
pub(super) fn rope_row(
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
pub(super) fn object_row(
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

//! Shadow maps of the vehicle's lights: what the rope, strands and markers hide from each.

use super::raster::{object_boxes, object_row, rope_boxes, rope_row, row_rays};
use super::CameraPose;
use crate::world::World;
use cavepi_core::frames::{Mat3, Pinhole, Vec3};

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
pub(super) struct ShadowMap {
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
    pub(super) fn new(world: &World, view_cam: &Pinhole, pos: Vec3, axis: Vec3, half_rad: f64) -> Self {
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
    pub(super) fn lit(&self, p: &Vec3) -> f64 {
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

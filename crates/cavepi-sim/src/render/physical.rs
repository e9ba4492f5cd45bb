//! The physically based underwater camera model (docs/rendering.md) on the exact geometry:
//! radiance with the vehicle's lights and backscatter, marine snow, motion blur and the sensor.

use super::lens::Lens;
use super::material::surface;
use super::raster::{object_boxes, object_row, rope_boxes, rope_row, row_rays};
use super::raycast::{primary, wall_reach, Hit};
use super::shadow::ShadowMap;
use super::{normal_table, CameraPose, Render};
use crate::world::World;
use cavepi_core::frames::{Mat3, Pinhole, Vec3};
use cavepi_core::messages::{GrayImage, RgbImage};
use cavepi_core::rng::Rng;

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

/// One exposure's radiance (scene units), range to the primary hit and the rope mask.
struct Radiance {
    rgb: Vec<[f32; 3]>,
    range_m: Vec<f32>,
    mask: GrayImage,
    classes: GrayImage,
}

/// The physical model's radiance at the camera for every pixel (docs/rendering.md), on the
/// same exact geometry as [`render`](super::render): the mask is the set of pixels whose primary ray hits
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

#[cfg(test)]
mod tests {
    use super::*;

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
}

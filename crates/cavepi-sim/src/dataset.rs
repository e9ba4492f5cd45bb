//! Labelled down-camera images from the twin with the physical camera model
//! (docs/rendering.md), for training and scoring segmenters: [`generate`] writes the
//! [`DatasetSpec`]'s images into a folder.
//!
//! Image `i` of a split depends only on `(seed, split, i)`: its world, pose, water, light,
//! camera settings, motion and noise are drawn from a generator seeded by them, so a data
//! set is byte-identical for a seed whatever the number of threads. Layout (what
//! `cavepi eval-seg --data DIR` reads): `images/NNNNNN.png`, `masks/NNNNNN.png` (0 =
//! background, 255 = caveline: exactly the pixels whose primary ray hits the rope),
//! `classes/NNNNNN.png` (the class id of every pixel's nearest surface: 0 background,
//! 1 caveline, 2 arrow, 3 cookie, 4 root, 5 moss, 6 other rope, 7 crack, 8 tank edge,
//! 9 wall, 10 ceiling; docs/rendering.md) and `meta.jsonl` (one line per image, in order).
//! With a decoy fraction F ([`DatasetSpec::decoy_frac`]) a fraction F of the images have
//! decoys: roots, moss and tank edges painted like the line.

use crate::optics::{preset, Optics};
use crate::render::{render_physical, BodyView, Motion};
use crate::scene::class;
use crate::sensors::CameraParams;
use crate::world::{WallSpec, World, WorldError, BUILTIN_WORLDS};
use cavepi_core::frames::{Euler, Vec3};
use cavepi_core::rng::Rng;
use cavepi_eval::images::{save_gray, save_rgb, ImageError};
use rayon::prelude::*;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// A split: how its conditions are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Training images.
    Train,
    /// Validation images: the training conditions, other draws.
    Val,
    /// Dark, turbid water, strong backscatter, dense snow, high gain, motion blur.
    Challenge,
}

impl Split {
    /// The split named `train`, `val` or `challenge`.
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "train" => Some(Split::Train),
            "val" => Some(Split::Val),
            "challenge" => Some(Split::Challenge),
            _ => None,
        }
    }

    /// Its name: `train`, `val` or `challenge`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Challenge => "challenge",
        }
    }

    /// Seed stream of image `i` (splits never share draws).
    fn stream(self, i: usize) -> u64 {
        let salt = match self {
            Split::Train => 1u64,
            Split::Val => 2,
            Split::Challenge => 3,
        };
        (salt << 40) | i as u64
    }
}

/// What a data set holds: the same spec gives byte-identical files.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetSpec {
    /// Number of images, 1 to 1,000,000 (file names have six digits).
    pub count: usize,
    /// Seed of every draw.
    pub seed: u64,
    /// How the conditions are drawn.
    pub split: Split,
    /// Worlds to sample: built-in names or TOML files (empty: every built-in world).
    pub worlds: Vec<String>,
    /// Image width, px (16 to 4096).
    pub width_px: u32,
    /// Image height, px (16 to 4096).
    pub height_px: u32,
    /// Fraction of the images with decoys (roots, moss and tank edges painted a line-like
    /// red), 0 to 1; the images without are those of a fraction 0.
    pub decoy_frac: f64,
    /// Fraction of the images in which the line takes another colour of cave line (white,
    /// yellow, orange, pink or a darker red), 0 to 1; the images without are those of a
    /// fraction 0.
    pub line_colour_frac: f64,
}

/// Counts of a written data set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DatasetSummary {
    /// Images written.
    pub images: usize,
    /// Images taken away from the line (empty masks).
    pub away: usize,
    /// Images with a marker or distractor (class 2 to 8) in view.
    pub distractors: usize,
    /// Images with decoys.
    pub decoys: usize,
}

/// A data set that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The spec is out of range.
    #[error("{0}")]
    Spec(String),
    /// A world failed to load.
    #[error("world {name}")]
    World {
        /// The world's name or file.
        name: String,
        /// Why.
        #[source]
        source: WorldError,
    },
    /// A folder could not be created.
    #[error("cannot create {path}")]
    CreateDir {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// `meta.jsonl` could not be written.
    #[error("cannot write {path}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },
    /// An image could not be written.
    #[error(transparent)]
    Image(#[from] ImageError),
}

impl DatasetSpec {
    /// Whether every field is in its range.
    pub fn check(&self) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::Spec(m));
        if self.count == 0 || self.count > 1_000_000 {
            return bad(format!("count {}: expected 1 to 1000000 images (file names have six digits)", self.count));
        }
        if !(16..=4096).contains(&self.width_px) || !(16..=4096).contains(&self.height_px) {
            return bad(format!("image size {}x{}: each side must be 16 to 4096 px", self.width_px, self.height_px));
        }
        if !(0.0..=1.0).contains(&self.decoy_frac) {
            return bad(format!("decoy fraction {}: expected a fraction from 0 to 1", self.decoy_frac));
        }
        if !(0.0..=1.0).contains(&self.line_colour_frac) {
            return bad(format!("line-colour fraction {}: expected a fraction from 0 to 1", self.line_colour_frac));
        }
        Ok(())
    }

    /// The worlds to sample, loaded.
    fn load_worlds(&self) -> Result<Vec<World>, DatasetError> {
        let names: Vec<String> = if self.worlds.is_empty() {
            BUILTIN_WORLDS.iter().map(|(n, _)| n.to_string()).collect()
        } else {
            self.worlds.clone()
        };
        names.iter().map(|n| World::load(n).map_err(|source| DatasetError::World { name: n.clone(), source })).collect()
    }
}

/// Fraction of images taken away from the line (their masks are empty).
const AWAY_FRAC: f64 = 0.1;
/// Seed-stream bit of the decoy draws: a generator of their own, so an image without decoys
/// is the same as it would be without the feature.
const DECOY_STREAM: u64 = 1 << 44;
/// Seed-stream bit of the line-colour draws ([`DatasetSpec::line_colour_frac`]), for the same reason.
const LINE_COLOUR_STREAM: u64 = 1 << 45;
/// Tries to find a pose away from the line that sees no rope.
const AWAY_TRIES: usize = 8;

/// The body's pose of one image, NED m and degrees.
#[derive(Debug, Clone, Copy, Serialize)]
struct PoseMeta {
    n_m: f64,
    e_m: f64,
    d_m: f64,
    roll_deg: f64,
    pitch_deg: f64,
    yaw_deg: f64,
}

/// One line of meta.jsonl.
#[derive(Debug, Clone, Serialize)]
struct Meta {
    id: String,
    split: &'static str,
    world: String,
    pose: PoseMeta,
    /// Height of the down camera above the floor below it, m.
    altitude_m: f64,
    /// Horizontal distance from the camera to the line, m.
    line_distance_m: f64,
    /// Taken away from the line on purpose.
    away: bool,
    /// Rope pixels in the mask.
    rope_px: u64,
    /// The classes in view other than the background, by name (docs/rendering.md), in id order.
    visible_classes: Vec<&'static str>,
    /// Whether a marker or distractor (class 2 to 8) is in view.
    distractors: bool,
    /// The line-like colour the world's roots, moss and tank edge were painted for this
    /// image (decoys; see [`Decoys`]), or null.
    decoy_rgb: Option<[u8; 3]>,
    /// The line's colour in this image when [`DatasetSpec::line_colour_frac`] changed it (absent: the world's).
    #[serde(skip_serializing_if = "Option::is_none")]
    line_rgb: Option<[u8; 3]>,
    water: String,
    /// Daylight at the camera's depth (the surface value times exp(-Kd z), green channel).
    light_level: f64,
    /// Turbidity: the backscatter coefficient, green channel, 1/m.
    turbidity_per_m: f64,
    lights_on: bool,
    gain: f64,
    exposure: f64,
    snow_per_m3: f64,
    vel_ned_mps: [f64; 3],
    rates_body_rps: [f64; 3],
    blur_subframes: u32,
    /// Seed of the pixel noise and particles.
    noise_seed: u64,
    /// Every parameter of the camera model.
    optics: Optics,
}

fn uniform(g: &mut Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * g.uniform()
}

/// Log-uniform in [lo, hi].
fn log_uniform(g: &mut Rng, lo: f64, hi: f64) -> f64 {
    (lo.ln() + (hi.ln() - lo.ln()) * g.uniform()).exp()
}

/// The conditions of one image: water, light and camera.
fn draw_optics(g: &mut Rng, split: Split) -> Optics {
    let pick = |g: &mut Rng, names: &[(&str, f64)]| {
        let total: f64 = names.iter().map(|(_, w)| w).sum();
        let mut x = g.uniform() * total;
        for (n, w) in names {
            if x < *w {
                return preset(n).expect("preset");
            }
            x -= w;
        }
        preset(names[names.len() - 1].0).expect("preset")
    };
    let scale3 = |v: [f64; 3], k: f64| [v[0] * k, v[1] * k, v[2] * k];
    match split {
        Split::Train | Split::Val => {
            let mut o = pick(g, &[("clear-spring", 0.3), ("tank", 0.3), ("coastal", 0.25), ("silty-cave", 0.15)]);
            o.beta_d_per_m = scale3(o.beta_d_per_m, uniform(g, 0.7, 1.4));
            o.beta_b_per_m = scale3(o.beta_b_per_m, log_uniform(g, 0.5, 2.0));
            o.b_inf_rgb = scale3(o.b_inf_rgb, uniform(g, 0.7, 1.3)).map(|x| x.min(1.0));
            o.daylight = if g.uniform() < 0.15 { 0.0 } else { o.daylight.max(0.2) * uniform(g, 0.3, 1.5) };
            o.lights_on = o.daylight < 0.05 || g.uniform() < 0.85;
            let k = uniform(g, 0.5, 1.5);
            o.lights.iter_mut().for_each(|l| l.intensity *= k);
            o.exposure = uniform(g, 0.7, 1.4);
            o.gain *= uniform(g, 1.0, 2.5);
            o.vignetting = uniform(g, 0.2, 0.7);
            o.snow_per_m3 = (o.snow_per_m3.max(20.0) * log_uniform(g, 0.3, 3.0)).min(1e4);
            o.blur_subframes = if g.uniform() < 0.3 { 3 } else { 1 };
            o.exposure_time_s = uniform(g, 1.0 / 120.0, 1.0 / 30.0);
            o
        }
        Split::Challenge => {
            let mut o = pick(g, &[("silty-cave", 0.7), ("coastal", 0.3)]);
            o.beta_d_per_m = scale3(o.beta_d_per_m, uniform(g, 1.0, 1.6));
            o.beta_b_per_m = scale3(o.beta_b_per_m, uniform(g, 1.5, 3.0)).map(|x| x.min(5.0));
            o.b_inf_rgb = scale3(o.b_inf_rgb, uniform(g, 0.8, 1.5)).map(|x| x.min(1.0));
            o.daylight = if g.uniform() < 0.7 { 0.0 } else { uniform(g, 0.05, 0.2) };
            o.lights_on = true;
            let k = uniform(g, 0.3, 1.0);
            o.lights.iter_mut().for_each(|l| l.intensity *= k);
            o.exposure = uniform(g, 0.5, 1.0);
            o.gain = uniform(g, 3.0, 8.0);
            o.vignetting = uniform(g, 0.4, 0.8);
            o.snow_per_m3 = uniform(g, 2000.0, 6000.0);
            o.blur_subframes = 3;
            o.exposure_time_s = uniform(g, 1.0 / 60.0, 1.0 / 20.0);
            o
        }
    }
}

/// A pose above the line (offset, yaw, roll / pitch jitter, altitude), inside the walls.
fn pose_on_line(g: &mut Rng, world: &World) -> (Vec3, Euler) {
    let line = &world.caveline;
    for _ in 0..20 {
        let s = g.uniform() * line.length_m();
        let (p, q) = (line.point_at(s), line.point_at(s + 0.05));
        let reverse = if g.uniform() < 0.2 { std::f64::consts::PI } else { 0.0 };
        let yaw = (q[1] - p[1]).atan2(q[0] - p[0]) + reverse + uniform(g, -40f64, 40.0).to_radians();
        let lateral = g.gauss(0.2).clamp(-0.6, 0.6);
        let (sy, cy) = yaw.sin_cos();
        let (n, e) = (p[0] - sy * lateral, p[1] + cy * lateral);
        if let Some(pose) = finish_pose(g, world, n, e, yaw) {
            return pose;
        }
    }
    // the line's own point at the mission's depth: always valid for a built-in world
    let p = line.point_at(0.0);
    (Vec3::new(p[0], p[1], world.spec.mission.target_depth_m), Euler::new(0.0, 0.0, 0.0))
}

/// Depth from an altitude drawn over the floor at (n, e), attitude jitter; None when (n, e)
/// is too close to a wall or the water too shallow.
fn finish_pose(g: &mut Rng, world: &World, n: f64, e: f64, yaw: f64) -> Option<(Vec3, Euler)> {
    if world.walls.penetration(n, e, 0.25).is_some() || !inside_boxes(world, n, e, 0.25) {
        return None;
    }
    let floor = world.floor.depth_m(n, e);
    let alt = uniform(g, 0.35, 1.6);
    // at least 0.12 m deep and 0.25 m above the floor (clamp needs a non-empty range)
    if floor < 0.37 {
        return None;
    }
    let d = (floor - alt).clamp(0.12, floor - 0.25);
    let att = Euler::new(g.gauss(4f64.to_radians()), g.gauss(4f64.to_radians()), yaw);
    Some((Vec3::new(n, e, d), att))
}

/// Whether (n, e) is at least `margin_m` inside every box wall (a tank) of the world.
fn inside_boxes(world: &World, n: f64, e: f64, margin_m: f64) -> bool {
    world.spec.walls.iter().all(|w| match w {
        WallSpec::Box { min_m, max_m, .. } => {
            n > min_m[0] + margin_m && n < max_m[0] - margin_m && e > min_m[1] + margin_m && e < max_m[1] - margin_m
        }
        WallSpec::Segment { .. } => true,
    })
}

/// A pose 1.5 to 5 m from the line, anywhere inside the walls.
fn pose_away(g: &mut Rng, world: &World) -> Option<(Vec3, Euler)> {
    let line = &world.caveline;
    for _ in 0..30 {
        let s = g.uniform() * line.length_m();
        let p = line.point_at(s);
        let ang = g.uniform() * std::f64::consts::TAU;
        let r = uniform(g, 1.5, 5.0);
        let (n, e) = (p[0] + r * ang.cos(), p[1] + r * ang.sin());
        if line.nearest_horizontal(n, e).0 < 1.2 {
            continue;
        }
        let yaw = g.uniform() * std::f64::consts::TAU;
        if let Some(pose) = finish_pose(g, world, n, e, yaw) {
            return Some(pose);
        }
    }
    None
}

/// A world index: uniform for train and val; the challenge split favours worlds with many
/// markers and distractors (weight 1 + objects / 10, at most 5).
fn pick_world(g: &mut Rng, worlds: &[World], split: Split) -> usize {
    if split != Split::Challenge {
        return (g.next_u64() % worlds.len() as u64) as usize;
    }
    let weight = |w: &World| {
        let objects = w.scene.as_ref().map_or(0, |s| s.strands.len() + s.markers.len() + s.cracks.len());
        1.0 + (objects as f64 / 10.0).min(4.0)
    };
    let total: f64 = worlds.iter().map(weight).sum();
    let mut x = g.uniform() * total;
    for (i, w) in worlds.iter().enumerate() {
        x -= weight(w);
        if x < 0.0 {
            return i;
        }
    }
    worlds.len() - 1
}

/// Decoys ([`DatasetSpec::decoy_frac`]): in a fraction of the images the world's roots, moss strands and tank edge take a
/// red like the line's, so that a segmenter must tell the line by its shape and context (a
/// thin rope on the floor) and not by its colour alone; a red-stained tank rim or a reddish
/// root fools the classical redness threshold. Other ropes keep their colour: a second rope
/// of the line's colour is ambiguous by its looks. Drawn from their own seed stream.
#[derive(Debug, Clone, Copy)]
struct Decoys {
    /// Whether this image has them (when its world has roots, moss or a tank edge).
    on: bool,
    /// The colour, RGB, or None for the line's own.
    rgb: Option<[u8; 3]>,
    /// Which strands take it (each root or moss strand with probability `strand_frac`).
    strand_frac: f64,
    /// Seed of the per-strand draws.
    strand_seed: u64,
    /// Width of a painted tank edge band, m (the world's own is 5 cm).
    edge_m: f64,
}

impl Decoys {
    /// Image `i`'s draw, with decoys in a fraction `frac` of the images.
    fn draw(seed: u64, split: Split, i: usize, frac: f64) -> Self {
        let mut g = Rng::new(seed, split.stream(i) | DECOY_STREAM);
        let on = g.uniform() < frac;
        // the line's own colour in a third of them, otherwise a red to red-brown
        let rgb = if g.uniform() < 1.0 / 3.0 {
            None
        } else {
            Some([
                uniform(&mut g, 140.0, 235.0) as u8,
                uniform(&mut g, 15.0, 75.0) as u8,
                uniform(&mut g, 15.0, 65.0) as u8,
            ])
        };
        let strand_frac = uniform(&mut g, 0.3, 1.0);
        Decoys { on, rgb, strand_frac, strand_seed: g.next_u64(), edge_m: uniform(&mut g, 0.02, 0.08) }
    }

    /// `world` painted with the decoys and their colour, or None when it has nothing to
    /// paint (no scene, or no roots, moss or tank edge) or the image has none.
    fn paint(&self, world: &World) -> Option<(World, [u8; 3])> {
        let sc = world.scene.as_ref().filter(|_| self.on)?;
        let strands = sc.strands.iter().any(|s| s.class_id == class::ROOT || s.class_id == class::MOSS);
        if !strands && sc.spec.tank_edge_m <= 0.0 {
            return None;
        }
        let rgb = self.rgb.unwrap_or(world.caveline.color_rgb);
        let mut w = world.clone();
        let sc = w.scene.as_mut().expect("scene");
        sc.spec.edge_rgb = rgb;
        if sc.spec.tank_edge_m > 0.0 {
            sc.spec.tank_edge_m = self.edge_m;
        }
        let mut g = Rng::new(self.strand_seed, 0);
        for s in sc.strands.iter_mut().filter(|s| s.class_id == class::ROOT || s.class_id == class::MOSS) {
            if g.uniform() < self.strand_frac {
                s.line.color_rgb = rgb;
            }
        }
        Some((w, rgb))
    }
}

/// Cave-line colours, RGB, before a jitter: white, yellow, orange, pink, a darker red. Divers
/// lay white, yellow and orange line most; the twin's worlds use red (210, 30, 30).
const LINE_PALETTE: [[f64; 3]; 5] =
    [[235.0, 235.0, 225.0], [225.0, 195.0, 40.0], [235.0, 120.0, 30.0], [225.0, 110.0, 150.0], [150.0, 25.0, 30.0]];

/// Image `i`'s line colour ([`DatasetSpec::line_colour_frac`]): with probability `frac` one of
/// [`LINE_PALETTE`], each channel jittered by up to 20, otherwise None (the world's own).
/// Drawn from its own seed stream.
fn draw_line_rgb(seed: u64, split: Split, i: usize, frac: f64) -> Option<[u8; 3]> {
    let mut g = Rng::new(seed, split.stream(i) | LINE_COLOUR_STREAM);
    if g.uniform() >= frac {
        return None;
    }
    let c = LINE_PALETTE[((g.uniform() * LINE_PALETTE.len() as f64) as usize).min(LINE_PALETTE.len() - 1)];
    Some(c.map(|v| (v + uniform(&mut g, -20.0, 20.0)).clamp(0.0, 255.0) as u8))
}

fn rope_px(mask: &cavepi_core::messages::GrayImage) -> u64 {
    mask.data.iter().filter(|&&m| m > 0).count() as u64
}

/// One image: its render and its meta line.
fn sample(
    worlds: &[World],
    cam: &CameraParams,
    seed: u64,
    split: Split,
    decoy_frac: f64,
    line_frac: f64,
    i: usize,
) -> (crate::render::Render, Meta) {
    let mut g = Rng::new(seed, split.stream(i));
    let optics = draw_optics(&mut g, split);
    let noise_seed = g.next_u64();
    let fast = split == Split::Challenge;
    let motion = Motion {
        vel_ned_mps: [g.gauss(if fast { 0.3 } else { 0.15 }), g.gauss(0.08), g.gauss(0.03)],
        rates_body_rps: [g.gauss(0.05), g.gauss(0.05), g.gauss(if fast { 0.5 } else { 0.2 })],
    };
    let mut away = g.uniform() < AWAY_FRAC;
    let mut wi = pick_world(&mut g, worlds, split);
    let decoys = Decoys::draw(seed, split, i, decoy_frac);
    let line_rgb = draw_line_rgb(seed, split, i, line_frac);
    // the world as this image sees it: its line recoloured and painted with its decoys, if any
    // (a decoy "in the line's colour" takes the recoloured line's)
    let view = |wi: usize| -> (std::borrow::Cow<World>, Option<[u8; 3]>) {
        let mut base = std::borrow::Cow::Borrowed(&worlds[wi]);
        if let Some(rgb) = line_rgb {
            base.to_mut().caveline.color_rgb = rgb;
        }
        match decoys.paint(&base) {
            Some((w, rgb)) => (std::borrow::Cow::Owned(w), Some(rgb)),
            None => (base, None),
        }
    };
    // the down camera's render of world `wi` from a pose, and the decoy colour it was painted with
    let shoot = |wi: usize, pos: Vec3, att: Euler| {
        let (world, decoy_rgb) = view(wi);
        let r = render_physical(
            &world,
            &cam.pinhole(),
            &BodyView::down(cam, pos, att),
            &optics,
            Some(&motion),
            Some(noise_seed),
        );
        (r, decoy_rgb)
    };
    let mut shot = None;
    if away {
        // a world and a pose that see no rope; a world too small for that is skipped
        for _ in 0..AWAY_TRIES {
            if let Some((pos, att)) = pose_away(&mut g, &worlds[wi]) {
                let (r, decoy_rgb) = shoot(wi, pos, att);
                if rope_px(&r.rope_mask) == 0 {
                    shot = Some((r, pos, att, decoy_rgb));
                    break;
                }
            }
            wi = pick_world(&mut g, worlds, split);
        }
        away = shot.is_some();
    }
    let (r, pos, att, decoy_rgb) = match shot {
        Some(s) => s,
        None => {
            let (pos, att) = pose_on_line(&mut g, &worlds[wi]);
            let (r, decoy_rgb) = shoot(wi, pos, att);
            (r, pos, att, decoy_rgb)
        }
    };
    let world = &worlds[wi];
    let cam_ned = BodyView::down(cam, pos, att).camera_pose().pos_ned_m;
    let mut seen = [false; 256];
    r.class_mask.data.iter().for_each(|&c| seen[c as usize] = true);
    let names = &class::NAMES;
    let visible_classes: Vec<&'static str> = (1..names.len()).filter(|&c| seen[c]).map(|c| names[c]).collect();
    let distractors = (2..=8).any(|c| seen[c]);
    let meta = Meta {
        id: format!("{i:06}"),
        split: split.name(),
        world: world.spec.name.clone(),
        pose: PoseMeta {
            n_m: pos.x,
            e_m: pos.y,
            d_m: pos.z,
            roll_deg: att.roll_rad.to_degrees(),
            pitch_deg: att.pitch_rad.to_degrees(),
            yaw_deg: att.yaw_rad.to_degrees().rem_euclid(360.0),
        },
        altitude_m: world.floor.depth_m(cam_ned.x, cam_ned.y) - cam_ned.z,
        line_distance_m: world.caveline.nearest_horizontal(cam_ned.x, cam_ned.y).0,
        away,
        rope_px: rope_px(&r.rope_mask),
        visible_classes,
        distractors,
        decoy_rgb,
        line_rgb,
        water: optics.water.clone(),
        light_level: optics.daylight * (-optics.kd_per_m[1] * cam_ned.z.max(0.0)).exp(),
        turbidity_per_m: optics.beta_b_per_m[1],
        lights_on: optics.lights_on,
        gain: optics.gain,
        exposure: optics.exposure,
        snow_per_m3: optics.snow_per_m3,
        vel_ned_mps: motion.vel_ned_mps,
        rates_body_rps: motion.rates_body_rps,
        blur_subframes: optics.blur_subframes,
        noise_seed,
        optics,
    };
    (r, meta)
}

/// Write the data set `spec` into `out_dir` (images/, masks/, classes/, meta.jsonl), the
/// images in parallel; `progress` is called once per image written.
pub fn generate(
    spec: &DatasetSpec,
    out_dir: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<DatasetSummary, DatasetError> {
    spec.check()?;
    let worlds = spec.load_worlds()?;
    let cam = CameraParams { width_px: spec.width_px, height_px: spec.height_px, ..CameraParams::default() };
    let (img_dir, mask_dir, class_dir) = (out_dir.join("images"), out_dir.join("masks"), out_dir.join("classes"));
    for d in [&img_dir, &mask_dir, &class_dir] {
        std::fs::create_dir_all(d).map_err(|source| DatasetError::CreateDir { path: d.clone(), source })?;
    }
    let metas: Vec<Meta> = (0..spec.count)
        .into_par_iter()
        .map(|i| -> Result<Meta, DatasetError> {
            let (r, meta) = sample(&worlds, &cam, spec.seed, spec.split, spec.decoy_frac, spec.line_colour_frac, i);
            save_rgb(&img_dir.join(format!("{i:06}.png")), &r.image)?;
            save_gray(&mask_dir.join(format!("{i:06}.png")), &r.rope_mask)?;
            save_gray(&class_dir.join(format!("{i:06}.png")), &r.class_mask)?;
            progress();
            Ok(meta)
        })
        .collect::<Result<_, _>>()?;
    let path = out_dir.join("meta.jsonl");
    let write_error = |source| DatasetError::Write { path: path.clone(), source };
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).map_err(write_error)?);
    for m in &metas {
        writeln!(f, "{}", serde_json::to_string(m).expect("a meta line serialises")).map_err(write_error)?;
    }
    f.flush().map_err(write_error)?;
    Ok(DatasetSummary {
        images: metas.len(),
        away: metas.iter().filter(|m| m.away).count(),
        distractors: metas.iter().filter(|m| m.distractors).count(),
        decoys: metas.iter().filter(|m| m.decoy_rgb.is_some()).count(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decoys(on: bool, rgb: Option<[u8; 3]>, strand_frac: f64) -> Decoys {
        Decoys { on, rgb, strand_frac, strand_seed: 7, edge_m: 0.03 }
    }

    fn strand_rgbs(w: &World, class_id: u8) -> Vec<[u8; 3]> {
        w.scene.as_ref().unwrap().strands.iter().filter(|s| s.class_id == class_id).map(|s| s.line.color_rgb).collect()
    }

    #[test]
    fn decoys_paint_roots_moss_and_the_tank_edge_and_nothing_else() {
        let red = [200, 30, 30];
        let grotto = World::load("cave-grotto").unwrap();
        let (g, rgb) = decoys(true, Some(red), 1.0).paint(&grotto).unwrap();
        assert_eq!(rgb, red);
        for c in [class::ROOT, class::MOSS] {
            assert!(!strand_rgbs(&g, c).is_empty());
            assert!(strand_rgbs(&g, c).iter().all(|&x| x == red), "class {c}");
            assert!(strand_rgbs(&grotto, c).iter().all(|&x| x != red), "the world itself is untouched");
        }
        // the line, the walls and every other part of the world are as loaded
        assert_eq!(g.caveline.color_rgb, grotto.caveline.color_rgb);
        assert_eq!(format!("{:?}", g.walls), format!("{:?}", grotto.walls));
        // another rope keeps its colour: one of the line's colour would be ambiguous
        let spring = World::load("spring-current").unwrap();
        let (s, _) = decoys(true, Some(red), 1.0).paint(&spring).unwrap();
        assert_eq!(strand_rgbs(&s, class::OTHER_ROPE), strand_rgbs(&spring, class::OTHER_ROPE));
        assert!(strand_rgbs(&s, class::MOSS).iter().all(|&x| x == red));
        // the tank: its edge band, in the drawn width; None is the line's own colour
        let tank = World::load("tank-rectangle").unwrap();
        let (t, rgb) = decoys(true, None, 1.0).paint(&tank).unwrap();
        assert_eq!(rgb, tank.caveline.color_rgb);
        let spec = &t.scene.as_ref().unwrap().spec;
        assert_eq!((spec.edge_rgb, spec.tank_edge_m), (tank.caveline.color_rgb, 0.03));
        // nothing to paint, or no decoys drawn
        assert!(decoys(true, Some(red), 1.0).paint(&World::load("hexagon").unwrap()).is_none());
        assert!(decoys(false, Some(red), 1.0).paint(&grotto).is_none());
        // a fraction of the strands
        let (h, _) = decoys(true, Some(red), 0.5).paint(&grotto).unwrap();
        let all: Vec<_> = [class::ROOT, class::MOSS].iter().flat_map(|&c| strand_rgbs(&h, c)).collect();
        let painted = all.iter().filter(|&&x| x == red).count();
        assert!(painted > 0 && painted < all.len(), "{painted} of {}", all.len());
    }

    #[test]
    fn decoys_share_of_each_split_and_their_colours() {
        for (split, want) in [(Split::Train, 0.4), (Split::Val, 0.25), (Split::Challenge, 0.6)] {
            let n = 4000;
            let d: Vec<Decoys> = (0..n).map(|i| Decoys::draw(9, split, i, want)).collect();
            let on = d.iter().filter(|d| d.on).count() as f64 / n as f64;
            assert!((on - want).abs() < 0.03, "{split:?}: {on}");
            let own = d.iter().filter(|d| d.rgb.is_none()).count() as f64 / n as f64;
            assert!((own - 1.0 / 3.0).abs() < 0.03, "{split:?}: the line's own colour in {own}");
            for d in &d {
                if let Some([r, g, b]) = d.rgb {
                    assert!(r >= 140 && g < 75 && b < 65, "{:?} is not a red", d.rgb);
                }
                assert!((0.02..0.08).contains(&d.edge_m) && (0.3..1.0).contains(&d.strand_frac));
            }
        }
        // the same image, the same draw; another image, another
        let draw = |i| format!("{:?}", Decoys::draw(9, Split::Train, i, 0.4));
        assert_eq!(draw(5), draw(5));
        assert_ne!(draw(5), draw(6));
        // none at 0, all at 1
        assert!((0..500).all(|i| !Decoys::draw(9, Split::Challenge, i, 0.0).on));
        assert!((0..500).all(|i| Decoys::draw(9, Split::Val, i, 1.0).on));
    }

    #[test]
    fn specs_out_of_range_are_refused() {
        let ok = DatasetSpec {
            count: 2,
            seed: 1,
            split: Split::Train,
            worlds: vec![],
            width_px: 96,
            height_px: 72,
            decoy_frac: 0.0,
            line_colour_frac: 1.0,
        };
        assert!(ok.check().is_ok());
        for bad in [
            DatasetSpec { count: 0, ..ok.clone() },
            DatasetSpec { count: 1_000_001, ..ok.clone() },
            DatasetSpec { width_px: 8, ..ok.clone() },
            DatasetSpec { height_px: 5000, ..ok.clone() },
            DatasetSpec { decoy_frac: 1.5, ..ok.clone() },
            DatasetSpec { line_colour_frac: f64::NAN, ..ok.clone() },
        ] {
            assert!(matches!(bad.check(), Err(DatasetError::Spec(_))), "{bad:?}");
        }
        let unknown = DatasetSpec { worlds: vec!["nowhere".into()], ..ok };
        let dir = std::env::temp_dir().join("cavepi-dataset-unknown-world");
        assert!(matches!(generate(&unknown, &dir, &|| ()), Err(DatasetError::World { .. })));
        for name in ["train", "val", "challenge"] {
            assert_eq!(Split::from_name(name).map(Split::name), Some(name));
        }
        assert_eq!(Split::from_name("test"), None);
    }
}

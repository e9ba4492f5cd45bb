//! Scene content (docs/worlds.md `[scene]`, docs/rendering.md class ids): class masks exact
//! to the primary ray, sag, burial, markers, and worlds without `[scene]` unchanged.

use cavepi_core::messages::{GrayImage, RgbImage};
use cavepi_eval::images::{load_gray, load_rgb, save_gray, save_rgb};
use cavepi_sim::render::{render_on_line, Render};
use cavepi_sim::sensors::CameraParams;
use cavepi_sim::world::{World, WorldSpec};
use std::path::{Path, PathBuf};

fn load(text: &str) -> World {
    World::new(WorldSpec::from_toml(text, "fixture").unwrap())
}

/// A few frames of `world` along its line, 96 x 72 (simple or physical renderer, as the
/// world says).
fn frames(world: &World) -> Vec<Render> {
    let cam = CameraParams { width_px: 96, height_px: 72, ..CameraParams::default() };
    [0.02, 0.3, 0.61]
        .iter()
        .enumerate()
        .map(|(k, frac)| render_on_line(world, &cam, *frac, 0.07, 0.2, Some(k as u64 + 1)))
        .collect()
}

const TANK_V1: &str = include_str!("fixtures/tank-rectangle-v1.toml");
const SLOPES_V1: &str = include_str!("fixtures/tank-slopes-v1.toml");
const HEIGHTMAP: &str = "name = \"hm\"\n[water]\ndepth_m = 3.0\n[floor]\nkind = \"heightmap\"\norigin_m = [0.0, 0.0]\n\
cell_m = 1.0\ndepths_m = [[3.0, 2.8, 3.1], [2.9, 2.5, 3.0], [3.0, 3.0, 2.7]]\ntile_m = 0.3\n[caveline]\n\
points_m = [[0.2, 0.2], [1.0, 1.0, 2.0], [1.8, 1.9]]\ndiameter_m = 0.01\n[vehicle]\nstart_m = [0.5, 0.5, 1.0]\n\
[mission]\ntarget_depth_m = 1.0\nduration_s = 10.0\n";

/// An image pixel matches its reference when no channel differs by more than this (8-bit).
///
/// The renderers shade in f64 and round to 8 bits at the end. Another CPU or compiler
/// (FMA contraction, a different libm's `exp`, `powf`, `sin`) moves a shaded value by a few
/// ulps, which changes a channel by one step where it lies next to a rounding boundary, two
/// where the tone curve is steep; 2 absorbs that and nothing a person would see.
const RGB_TOL: u8 = 2;

/// The fraction of an image's pixels that may differ by more than [`RGB_TOL`].
///
/// A ray that grazes an edge (tile grout, a wall corner, the floor meeting a wall, a cell
/// boundary of the height map) may land on the other surface under other rounding and
/// differ by much more than [`RGB_TOL`]; 0.5 % of 96 x 72 is 34 pixels, room for a few such
/// edge pixels, while a real change of colour, lighting, noise or geometry moves hundreds.
const RGB_OVER_FRAC: f64 = 0.005;

/// An image to write to the diff folder.
enum Out<'a> {
    Rgb(&'a RgbImage),
    Gray(&'a GrayImage),
}

/// Reference renders, written under `tests/data/golden-scene/` and compared there.
struct Golden {
    dir: PathBuf,
    out: PathBuf,
    bless: bool,
    written: usize,
    failures: Vec<String>,
}

impl Golden {
    fn new() -> Self {
        let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("golden-scene-diff");
        let _ = std::fs::remove_dir_all(&out);
        Golden {
            dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden-scene"),
            out,
            bless: std::env::var("CAVEPI_BLESS").is_ok_and(|v| v == "1"),
            written: 0,
            failures: Vec::new(),
        }
    }

    /// The reference `name`.png, or `None` (and a failure) where it is missing.
    fn reference(&mut self, name: &str) -> Option<PathBuf> {
        let path = self.dir.join(format!("{name}.png"));
        if path.is_file() {
            Some(path)
        } else {
            self.failures.push(format!(
                "{}: the reference is missing (CAVEPI_BLESS=1 writes it from the current renderer)",
                path.display()
            ));
            None
        }
    }

    /// Writes `files` to the diff folder and returns their paths.
    fn write_out(&self, files: &[(&str, Out)]) -> String {
        std::fs::create_dir_all(&self.out).unwrap();
        let paths: Vec<String> = files
            .iter()
            .map(|(name, img)| {
                let p = self.out.join(format!("{name}.png"));
                match img {
                    Out::Rgb(img) => save_rgb(&p, img).unwrap(),
                    Out::Gray(img) => save_gray(&p, img).unwrap(),
                }
                p.display().to_string()
            })
            .collect();
        paths.join(", ")
    }

    fn check_rgb(&mut self, name: &str, got: &RgbImage) {
        if self.bless {
            std::fs::create_dir_all(&self.dir).unwrap();
            save_rgb(&self.dir.join(format!("{name}.png")), got).unwrap();
            self.written += 1;
            return;
        }
        let Some(path) = self.reference(name) else { return };
        let want = load_rgb(&path).unwrap_or_else(|e| panic!("{e}"));
        let msg = if (want.width, want.height) != (got.width, got.height) {
            format!("rendered {}x{}, the reference is {}x{}", got.width, got.height, want.width, want.height)
        } else if let Some((msg, diff)) = rgb_diff(&want, got) {
            let paths = self.write_out(&[(name, Out::Rgb(got)), (&format!("{name}-diff"), Out::Rgb(&diff))]);
            format!("{msg}; rendered image and diff (|diff| x 16) in {paths}")
        } else {
            return;
        };
        self.failures.push(format!("{}: {msg}", path.display()));
    }

    fn check_mask(&mut self, name: &str, got: &GrayImage) {
        if self.bless {
            std::fs::create_dir_all(&self.dir).unwrap();
            save_gray(&self.dir.join(format!("{name}.png")), got).unwrap();
            self.written += 1;
            return;
        }
        let Some(path) = self.reference(name) else { return };
        let want = load_gray(&path).unwrap_or_else(|e| panic!("{e}"));
        let msg = if (want.width, want.height) != (got.width, got.height) {
            format!("rendered {}x{}, the reference is {}x{}", got.width, got.height, want.width, want.height)
        } else if want.data != got.data {
            let w = want.width as usize;
            let differ: Vec<usize> = (0..want.data.len()).filter(|&i| want.data[i] != got.data[i]).collect();
            let first: Vec<String> = differ
                .iter()
                .take(5)
                .map(|&i| format!("({}, {}) rendered {} reference {}", i % w, i / w, got.data[i], want.data[i]))
                .collect();
            let mut diff = GrayImage::new(want.width, want.height);
            for &i in &differ {
                diff.data[i] = 255;
            }
            let paths = self.write_out(&[(name, Out::Gray(got)), (&format!("{name}-diff"), Out::Gray(&diff))]);
            format!(
                "the rope mask must match exactly: {} of {} px differ, first at (x, y) {}; rendered mask and diff \
                 (255 where they differ) in {paths}",
                differ.len(),
                want.data.len(),
                first.join(", ")
            )
        } else {
            return;
        };
        self.failures.push(format!("{}: {msg}", path.display()));
    }
}

/// How `got` differs from `want` (the same size): `None` within [`RGB_TOL`] and
/// [`RGB_OVER_FRAC`], else a summary and an image of |diff| x 16 per channel.
fn rgb_diff(want: &RgbImage, got: &RgbImage) -> Option<(String, RgbImage)> {
    let w = want.width as usize;
    let n_px = w * want.height as usize;
    let mut diff = RgbImage::new(want.width, want.height);
    let (mut max, mut sum, mut over) = (0u8, 0u64, 0usize);
    let mut bbox: Option<[usize; 4]> = None;
    for i in 0..n_px {
        let mut px = 0u8;
        for c in 3 * i..3 * i + 3 {
            let d = want.data[c].abs_diff(got.data[c]);
            diff.data[c] = d.saturating_mul(16);
            sum += d as u64;
            px = px.max(d);
        }
        max = max.max(px);
        over += (px > RGB_TOL) as usize;
        if px > 0 {
            let (x, y) = (i % w, i / w);
            bbox = Some(bbox.map_or([x, y, x, y], |b| [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)]));
        }
    }
    let allowed = (RGB_OVER_FRAC * n_px as f64).floor() as usize;
    if over <= allowed {
        return None;
    }
    let b = bbox.unwrap();
    let msg = format!(
        "{over} of {n_px} px differ by more than {RGB_TOL} in a channel (at most {allowed} may); max |diff| {max}, \
         mean |diff| {:.3}, differing pixels within x {}..={}, y {}..={}",
        sum as f64 / (3 * n_px) as f64,
        b[0],
        b[2],
        b[1],
        b[3]
    );
    Some((msg, diff))
}

/// Worlds written before `[scene]` existed render as they did: three frames of each of five
/// such worlds, their colour image and rope mask, against the reference PNGs in
/// `tests/data/golden-scene/` (`<world>-<frame>.png`, `<world>-<frame>-mask.png`). The
/// references are the renderer's output before scene content was added, the physical ones
/// with the shadows that came later switched off. The height map's were retaken when its
/// normal became the bilinear patch's exact gradient: the finite difference it replaced
/// differed only within 1 mm of a cell's edge, where it averaged the two cells.
///
/// The rope mask must match exactly, the image within [`RGB_TOL`] and [`RGB_OVER_FRAC`]
/// (float rounding differs between CPUs and compilers). A mismatch names the reference,
/// says how far off it is and writes the rendered image and a diff image under the test
/// target's tmp folder (`golden-scene-diff/`); a missing reference fails.
///
/// `CAVEPI_BLESS=1 cargo test --release -p cavepi-sim --test scene worlds_without_scene`
/// writes the references from the current renderer instead of comparing; do that only for
/// an intended change of how these worlds look, and look at the new images.
#[test]
fn worlds_without_scene_render_as_before() {
    let phys = |t: &str| format!("{t}\n[optics]\nwater = \"silty-cave\"\nsnow_per_m3 = 300.0\nshadows = false\n");
    let worlds = [
        ("tank-v1-simple", load(TANK_V1)),
        ("slopes-v1-simple", load(SLOPES_V1)),
        ("heightmap-simple", load(HEIGHTMAP)),
        ("tank-v1-physical", load(&phys(TANK_V1))),
        ("heightmap-physical", load(&phys(HEIGHTMAP))),
    ];
    let mut golden = Golden::new();
    let mut n = 0;
    for (world, w) in &worlds {
        for (k, r) in frames(w).iter().enumerate() {
            golden.check_rgb(&format!("{world}-{k}"), &r.image);
            golden.check_mask(&format!("{world}-{k}-mask"), &r.rope_mask);
            n += 2;
        }
    }
    if golden.bless {
        eprintln!("CAVEPI_BLESS=1: wrote {} reference images to {}", golden.written, golden.dir.display());
        return;
    }
    assert!(
        golden.failures.is_empty(),
        "{} of {n} renders differ from their references:\n{}",
        golden.failures.len(),
        golden.failures.join("\n")
    );
}

use cavepi_core::frames::{Euler, Pinhole, Vec3};
use cavepi_sim::render::{first_hit_class, render, render_physical, BodyView, CameraPose, Shading};
use cavepi_sim::scene::class;

/// A 2 m deep tank with a rope along north, markers on it, a root, moss, another rope and a
/// crack beside it, the tank's edge band and a ceiling-free surface; `extra` is appended
/// to `[caveline]`, `scene` to `[scene]`.
fn busy_world(extra: &str, scene: &str) -> World {
    let text = format!(
        "name = \"busy\"\n[water]\ndepth_m = 2.0\n[floor]\nkind = \"flat\"\ncolor_rgb = [150, 150, 140]\n\
         [[walls]]\nkind = \"box\"\nmin_m = [-3.0, -0.9]\nmax_m = [3.0, 3.0]\n\
         [caveline]\npoints_m = [[-3.0, 0.0], [3.0, 0.0]]\ndiameter_m = 0.04\n{extra}\n\
         [scene]\nfloor_material = \"rock\"\nwall_material = \"tiles\"\ntank_edge_m = 0.08\nseed = 5\n{scene}\n\
         [[scene.markers]]\nkind = \"arrow\"\ns_m = 2.8\nsize_m = 0.12\n\
         [[scene.markers]]\nkind = \"cookie\"\ns_m = 3.3\nsize_m = 0.08\n\
         [[scene.strands]]\nkind = \"root\"\npoints_m = [[-0.5, 0.3], [0.0, 0.45, 1.9], [0.5, 0.3]]\ndiameter_m = 0.03\n\
         [[scene.strands]]\nkind = \"rope\"\npoints_m = [[-0.6, -0.4], [0.7, -0.2]]\ndiameter_m = 0.02\n\
         [[scene.scatter]]\nkind = \"moss\"\ncount = 6\nwithin_m = 0.5\n\
         [[scene.cracks]]\npoints_m = [[-0.6, 0.6], [0.6, 0.7]]\nwidth_m = 0.04\n\
         [vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n"
    );
    World::new(WorldSpec::from_toml(&text, "busy").unwrap())
}

fn down_pose(n: f64, e: f64, d: f64, yaw: f64) -> CameraPose {
    let r = Euler::new(0.0, 0.0, yaw).rot_body_to_ned();
    CameraPose { pos_ned_m: Vec3::new(n, e, d), rot_opt_to_ned: r * cavepi_core::frames::rot_down_optical_to_body() }
}

/// Every pixel's class is the class of the first surface its primary ray hits, computed
/// without bounding boxes; the caveline's class is exactly the rope mask.
#[test]
fn class_mask_is_the_primary_ray_hit() {
    let world = busy_world("", "");
    let cam = Pinhole::from_hfov(96, 72, 1.396);
    let phys = cavepi_sim::optics::preset("tank").unwrap();
    for (k, pose) in [down_pose(0.0, 0.0, 1.0, 0.3), down_pose(0.0, -0.5, 1.2, 0.0), down_pose(-2.0, -0.5, 0.6, 0.0)]
        .iter()
        .enumerate()
    {
        let simple = render(&world, &cam, pose, &Shading::default(), Some(1));
        let physical = render_physical(&world, &cam, &BodyView::from_down_camera(pose), &phys, None, Some(1));
        assert_eq!(simple.class_mask.data, physical.class_mask.data, "pose {k}");
        let mut seen = [0usize; 11];
        for v in 0..72u32 {
            for u in 0..96u32 {
                let d = (pose.rot_opt_to_ned * cam.ray(u as f64 + 0.5, v as f64 + 0.5)).normalize();
                let want = first_hit_class(&world, &pose.pos_ned_m, &d);
                let got = simple.class_mask.get(u, v);
                assert_eq!(got, want, "pose {k} pixel {u},{v}");
                assert_eq!(got == class::CAVELINE, simple.rope_mask.get(u, v) == 255);
                seen[got as usize] += 1;
            }
        }
        if k == 0 {
            for c in [class::CAVELINE, class::ROOT, class::OTHER_ROPE, class::CRACK] {
                assert!(seen[c as usize] > 0, "class {c} not in view: {seen:?}");
            }
        }
        if k == 1 {
            for c in [class::ARROW, class::COOKIE, class::WALL, class::TANK_EDGE] {
                assert!(seen[c as usize] > 0, "class {c} not in view: {seen:?}");
            }
        }
    }
}

/// A buried section is hidden by the floor: the rope's mask shrinks as burial grows,
/// and is gone where the rope is fully under.
#[test]
fn burial_hides_the_rope() {
    // a narrow field of view: the rope is about 30 px wide
    let cam = Pinhole::from_hfov(160, 120, 0.4);
    let pose = down_pose(0.0, 0.0, 1.2, 0.0);
    let area = |frac: Option<f64>| {
        let extra = frac
            .map_or(String::new(), |f| format!("[[caveline.buried]]\nfrom_s_m = 1.5\nto_s_m = 4.5\nfraction = {f}\n"));
        let r = render(&busy_world(&extra, ""), &cam, &pose, &Shading::default(), None);
        r.rope_mask.data.iter().filter(|&&m| m > 0).count()
    };
    let fracs = [None, Some(0.0), Some(0.3), Some(0.55), Some(0.7), Some(0.85), Some(0.95), Some(1.0)];
    let a: Vec<usize> = fracs.iter().map(|f| area(*f)).collect();
    assert_eq!(a[0], a[1], "burial 0 is lying on the floor");
    // seen from above, burying the lower half hides (almost) nothing...
    assert!(a[2] * 100 >= a[0] * 97, "{a:?}");
    // ... and from there the visible width 2 sqrt(r^2 - h^2) shrinks to nothing
    for w in a[2..].windows(2) {
        assert!(w[1] < w[0], "mask area must shrink with burial: {a:?}");
    }
    let r: f64 = 0.02;
    let h = 2.0 * r * 0.85 - r; // the centre's depth under the floor at fraction 0.85
    let want = a[0] as f64 * (r * r - h * h).sqrt() / r;
    assert!((a[5] as f64 - want).abs() < 0.25 * want, "{a:?}: at 0.85 expected about {want:.0}");
    // fully buried over the whole view (s 1.5 .. 4.5 covers n -1.5 .. 1.5, the view +-0.3 m)
    assert_eq!(a[7], 0, "{a:?}");
}

/// Sag: the middle of a span between two tie-offs hangs `sag_m` below their chord, and a
/// rope that would sag into the floor lies on it.
#[test]
fn sag_lowers_mid_span() {
    let text = |sag: f64| {
        format!(
            "name = \"s\"\n[water]\ndepth_m = 2.0\n[caveline]\npoints_m = [[0.0, 0.0, 1.0], [4.0, 0.0, 1.4]]\n\
             sag_m = {sag}\n[vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n"
        )
    };
    let w = load(&text(0.25));
    let mid = w.caveline.point_at(2.0);
    assert!((mid[2] - (1.2 + 0.25)).abs() < 1e-9, "{mid:?}");
    let q = w.caveline.point_at(1.0); // t = 1/4: 4 sag t (1 - t) = 0.75 sag
    assert!((q[2] - (1.1 + 0.75 * 0.25)).abs() < 1e-9, "{q:?}");
    assert!((w.caveline.length_m() - 4.0).abs() < 1e-9);
    let deep = load(&text(1.5));
    let r = deep.caveline.radius_m;
    assert!((deep.caveline.point_at(2.0)[2] - (2.0 - r)).abs() < 1e-9);
    // no sag: the chord
    assert!((load(&text(0.0)).caveline.point_at(2.0)[2] - 1.2).abs() < 1e-9);
}

/// A marker sits at its arc length on the line, with its class, and an arrow points the
/// way it is told.
#[test]
fn markers_at_their_arc_length() {
    let world = busy_world("", "");
    let sc = world.scene.as_ref().unwrap();
    let (arrow, cookie) = (&sc.markers[0], &sc.markers[1]);
    // the line starts at n = -3: s 2.8 is n = -0.2, s 3.3 is n = 0.3
    assert!((arrow.centre_ned_m[0] + 0.2).abs() < 1e-9 && arrow.centre_ned_m[1].abs() < 1e-9);
    assert!((cookie.centre_ned_m[0] - 0.3).abs() < 1e-9);
    assert_eq!(arrow.dir_ne, [1.0, 0.0]);
    let cam = Pinhole::from_hfov(160, 160, 1.0);
    let class_at = |w: &World, n: f64, e: f64| {
        let pose = down_pose(0.0, 0.0, 1.0, 0.0);
        let r = render(w, &cam, &pose, &Shading::default(), None);
        // optical x = east (right), y = -north ... project the NED point
        let p = pose.rot_opt_to_ned.transpose() * (Vec3::new(n, e, arrow.centre_ned_m[2]) - pose.pos_ned_m);
        let (u, v) = cam.project(&p).unwrap();
        r.class_mask.get(u as u32, v as u32)
    };
    assert_eq!(class_at(&world, 0.3, 0.0), class::COOKIE);
    assert_eq!(class_at(&world, -0.2 + 0.05, 0.0), class::ARROW); // towards the tip
    assert_eq!(class_at(&world, -0.2 - 0.03, 0.025), class::ARROW); // near a base corner
    assert_ne!(class_at(&world, -0.2 + 0.05, 0.03), class::ARROW); // beside the tip: narrow
    let mut back = busy_world("", "").spec.clone();
    back.scene.as_mut().unwrap().markers[0].direction = cavepi_sim::scene::Direction::Backward;
    let back = World::new(back);
    assert_eq!(back.scene.as_ref().unwrap().markers[0].dir_ne, [-1.0, 0.0]);
    assert_eq!(class_at(&back, -0.2 - 0.05, 0.0), class::ARROW);
    assert_ne!(class_at(&back, -0.2 - 0.03, 0.025), class::ARROW); // now near the tip: narrow
    assert_ne!(class_at(&world, 0.3 + 0.05, 0.0), class::COOKIE); // past the cookie's rim
}

/// Same seed, same bytes (images, masks, class masks) for the busy built-in worlds; another
/// seed, other noise.
#[test]
fn scene_worlds_are_deterministic() {
    let cam = CameraParams { width_px: 64, height_px: 48, ..CameraParams::default() };
    for name in ["cave-grotto", "spring-current", "tank-rectangle"] {
        let w = World::load(name).unwrap();
        let a = render_on_line(&w, &cam, 0.4, 0.05, 0.1, Some(9));
        let b = render_on_line(&World::load(name).unwrap(), &cam, 0.4, 0.05, 0.1, Some(9));
        assert_eq!(a.image.data, b.image.data, "{name}");
        assert_eq!(a.class_mask.data, b.class_mask.data, "{name}");
        let c = render_on_line(&w, &cam, 0.4, 0.05, 0.1, Some(10));
        assert_ne!(a.image.data, c.image.data, "{name}");
        assert_eq!(a.class_mask.data, c.class_mask.data, "{name}: geometry does not depend on the noise");
    }
}

/// The two physical worlds: the spring's bed, daylight and current; the grotto's ceiling,
/// darkness, roots, moss and arrows pointing to the exit; and the tanks' tiles and edge band.
#[test]
fn new_worlds_load_and_validate() {
    let spring = World::load("spring-current").unwrap();
    assert!(spring.caveline.closed && (spring.caveline.length_m() - 20.0).abs() < 0.1);
    let (mut lo, mut hi) = (f64::INFINITY, 0f64);
    for i in 0..50 {
        for j in 0..50 {
            let d = spring.floor.depth_m(i as f64 * 0.5, j as f64 * 0.5);
            (lo, hi) = (lo.min(d), hi.max(d));
        }
    }
    assert!(lo >= 2.0 && hi <= 6.0 && hi - lo > 3.0, "bed {lo} .. {hi}");
    assert!(spring.optics.as_ref().unwrap().daylight > 0.0);
    assert!(spring.spec.water.current_mps.iter().any(|c| *c != 0.0));
    let cave = World::load("cave-grotto").unwrap();
    let sc = cave.scene.as_ref().unwrap();
    let ceiling = sc.spec.ceiling_depth_m.unwrap();
    assert!((15.0..=30.0).contains(&ceiling));
    for p in &cave.caveline.points {
        assert!(p[2] > ceiling && p[2] <= 30.0);
    }
    assert_eq!(cave.optics.as_ref().unwrap().daylight, 0.0);
    assert!(
        sc.strands.iter().any(|s| s.class_id == class::ROOT) && sc.strands.iter().any(|s| s.class_id == class::MOSS)
    );
    // every arrow points back along the line, to the exit at arc length 0
    let arrows: Vec<_> = sc.markers.iter().filter(|m| m.class_id == class::ARROW).collect();
    assert!(arrows.len() >= 3);
    for m in arrows {
        let (_, s, _) = cave.caveline.nearest_horizontal(m.centre_ned_m[0], m.centre_ned_m[1]);
        let ahead = [m.centre_ned_m[0] + 0.05 * m.dir_ne[0], m.centre_ned_m[1] + 0.05 * m.dir_ne[1]];
        assert!(cave.caveline.nearest_horizontal(ahead[0], ahead[1]).1 < s);
    }
    // the tanks look like tanks: tiles and the edge band in view
    let tank = World::load("tank-rectangle").unwrap();
    let cam = CameraParams { width_px: 96, height_px: 72, ..CameraParams::default() };
    let r = render_on_line(&tank, &cam, 0.05, 0.0, 0.0, None);
    assert!(r.class_mask.data.contains(&class::TANK_EDGE));
}

fn scene_err(extra: &str) -> String {
    let text = format!(
        "name = \"x\"\n[water]\ndepth_m = 2.0\n[caveline]\npoints_m = [[0.0, 0.0], [1.0, 0.0]]\n\
         [vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n{extra}"
    );
    WorldSpec::from_toml(&text, "my.toml").unwrap_err().to_string()
}

/// Bad scene keys are errors naming the key.
#[test]
fn invalid_scene_keys_name_the_key() {
    for (extra, key) in [
        ("[scene]\ntexture_contrast = 2.0\n", "scene.texture_contrast"),
        ("[scene]\nflor_material = \"sand\"\n", "flor_material"),
        ("[scene]\nfloor_material = \"lava\"\n", "lava"),
        ("[scene]\nceiling_depth_m = 1.0\n", "scene.ceiling_depth_m"),
        ("[scene]\n[[scene.markers]]\nkind = \"arrow\"\ns_m = 0.5\nsize_m = 0.0\n", "scene.markers[0].size_m"),
        ("[scene]\n[[scene.markers]]\nkind = \"flag\"\ns_m = 0.5\n", "flag"),
        ("[scene]\n[[scene.strands]]\nkind = \"root\"\npoints_m = [[0.0, 0.0]]\n", "scene.strands[0].points_m"),
        (
            "[scene]\n[[scene.scatter]]\nkind = \"moss\"\ncount = 3\nlength_m = [1.0, 0.5]\n",
            "scene.scatter[0].length_m",
        ),
        ("[scene]\n[[scene.cracks]]\npoints_m = [[0.0, 0.0], [1.0, 0.0]]\nwidth_m = -1.0\n", "scene.cracks[0].width_m"),
    ] {
        let e = scene_err(extra);
        assert!(e.contains("my.toml") && e.contains(key), "{key}: {e}");
    }
    let line = |k: &str| {
        let text = format!(
            "name = \"x\"\n[water]\ndepth_m = 2.0\n[caveline]\npoints_m = [[0.0, 0.0], [1.0, 0.0]]\n{k}\n\
             [vehicle]\nstart_m = [0.0, 0.0, 0.5]\n[mission]\ntarget_depth_m = 0.5\nduration_s = 10.0\n"
        );
        WorldSpec::from_toml(&text, "my.toml").unwrap_err().to_string()
    };
    assert!(line("sag_m = -0.1").contains("caveline.sag_m"));
    assert!(line("[[caveline.buried]]\nfrom_s_m = 0.0\nto_s_m = 1.0\nfraction = 1.5")
        .contains("caveline.buried[0].fraction"));
    assert!(
        line("[[caveline.buried]]\nfrom_s_m = 1.0\nto_s_m = 0.5\nfraction = 0.5").contains("caveline.buried[0].to_s_m")
    );
}

/// A root with bark (the default `root_look`) tapers from its start to 40 % at its tip,
/// rests on the floor along its length, and its colour varies with the furrows; with
/// `root_look = "rope"` it is the uniform, flat-coloured capsule chain it was. The root
/// covers fewer pixels tapered, and its class mask is still exactly its geometry
/// (`class_mask_is_the_primary_ray_hit` renders the default look).
#[test]
fn roots_taper_and_have_bark() {
    let root = "[[scene.strands]]\nkind = \"root\"\npoints_m = [[-0.6, 0.5], [-0.2, 0.55], [0.2, 0.5], [0.6, 0.55]]\n\
                diameter_m = 0.03\ncolor_rgb = [170, 50, 40]\n";
    let bark = busy_world("", root);
    let rope = busy_world("", &format!("root_look = \"rope\"\n{root}"));
    // this root is the first strand: it comes first in the file
    let pick = |w: &World| w.scene.as_ref().unwrap().strands[0].clone();
    let (b, r) = (pick(&bark), pick(&rope));
    assert!(r.bark_seed.is_none() && r.line.seg_radius_m.is_empty());
    assert!(b.bark_seed.is_some());
    let radii: Vec<f64> = (0..b.line.n_segments()).map(|i| b.line.seg_radius(i)).collect();
    assert!(radii.windows(2).all(|w| w[1] < w[0]), "{radii:?}");
    assert!(radii[0] <= 0.015 && radii[0] > 0.013, "{radii:?}");
    let tip = *radii.last().unwrap();
    assert!(tip > 0.4 * 0.015 && tip < 0.55 * 0.015, "{radii:?}");
    // resting on the flat floor (2 m) everywhere: the centre a radius above it
    for (i, p) in b.line.points.iter().enumerate().skip(1).take(b.line.n_segments() - 1) {
        let r_here = 0.5 * (radii[i - 1] + radii[i]);
        assert!((2.0 - p[2] - r_here).abs() < 0.002, "point {i}: depth {} radius {r_here}", p[2]);
    }
    // the rope look: one colour; the bark: 0.55 to 1.15 of it, and not the same everywhere
    let mut ks = Vec::new();
    for seg in 0..b.line.n_segments() {
        let (a, z) = b.line.segment(seg);
        for j in 0..20 {
            let t = j as f64 / 20.0;
            let ang = j as f64 * 0.7;
            let c = [a[0] + t * (z[0] - a[0]), a[1] + t * (z[1] - a[1]), a[2] + t * (z[2] - a[2])];
            let n = Vec3::new(0.0, ang.cos(), -ang.sin());
            let p = Vec3::from(c) + n * b.line.seg_radius(seg);
            assert_eq!(r.albedo(seg, &p, &n), [170.0, 50.0, 40.0]);
            let got = b.albedo(seg, &p, &n);
            let k = got[0] / 170.0;
            assert!((0.55..=1.15).contains(&k), "{got:?}");
            assert!((got[1] / 50.0 - k).abs() < 1e-9 && (got[2] / 40.0 - k).abs() < 1e-9);
            ks.push(k);
        }
    }
    let (lo, hi) = ks.iter().fold((f64::INFINITY, 0.0f64), |(l, h), &k| (l.min(k), h.max(k)));
    assert!(hi - lo > 0.25, "bark varies too little: {lo} to {hi}");
    // fewer root pixels when tapered, seen from above
    let cam = Pinhole::from_hfov(160, 120, 0.9);
    let pose = down_pose(0.0, 0.5, 1.0, 0.0);
    let count = |w: &World| {
        let m = render(w, &cam, &pose, &Shading::default(), None).class_mask;
        m.data.iter().filter(|&&c| c == class::ROOT).count()
    };
    let (nb, nr) = (count(&bark), count(&rope));
    assert!(nr > 200 && (nb as f64) < 0.85 * nr as f64 && (nb as f64) > 0.5 * nr as f64, "bark {nb} px, rope {nr} px");
}

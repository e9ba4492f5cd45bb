//! Scene content (docs/worlds.md `[scene]`, docs/rendering.md class ids): class masks exact
//! to the primary ray, sag, burial, markers, and worlds without `[scene]` unchanged.

use cavepi_sim::render::render_on_line;
use cavepi_sim::sensors::CameraParams;
use cavepi_sim::world::{World, WorldSpec};

/// FNV-1a over bytes.
fn fnv(bytes: &[u8], mut h: u64) -> u64 {
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

fn load(text: &str) -> World {
    World::new(WorldSpec::from_toml(text, "fixture").unwrap())
}

/// Hash of the image and rope mask of a few frames of `world` (simple and physical renderer).
fn frames_hash(world: &World) -> u64 {
    let cam = CameraParams { width_px: 96, height_px: 72, ..CameraParams::default() };
    let mut h = 0xcbf2_9ce4_8422_2325;
    for (k, frac) in [0.02, 0.3, 0.61].iter().enumerate() {
        let r = render_on_line(world, &cam, *frac, 0.07, 0.2, Some(k as u64 + 1));
        h = fnv(&r.image.data, h);
        h = fnv(&r.rope_mask.data, h);
    }
    h
}

const TANK_V1: &str = include_str!("fixtures/tank-rectangle-v1.toml");
const SLOPES_V1: &str = include_str!("fixtures/tank-slopes-v1.toml");
const HEIGHTMAP: &str = "name = \"hm\"\n[water]\ndepth_m = 3.0\n[floor]\nkind = \"heightmap\"\norigin_m = [0.0, 0.0]\n\
cell_m = 1.0\ndepths_m = [[3.0, 2.8, 3.1], [2.9, 2.5, 3.0], [3.0, 3.0, 2.7]]\ntile_m = 0.3\n[caveline]\n\
points_m = [[0.2, 0.2], [1.0, 1.0, 2.0], [1.8, 1.9]]\ndiameter_m = 0.01\n[vehicle]\nstart_m = [0.5, 0.5, 1.0]\n\
[mission]\ntarget_depth_m = 1.0\nduration_s = 10.0\n";

/// Worlds written before `[scene]` existed render bit for bit as they did (hashes taken
/// from the renderer before scene content was added; the physical ones with the shadows that
/// came later switched off). The height map's two were retaken when its normal became the
/// bilinear patch's exact gradient: the finite difference it replaced differed only within
/// 1 mm of a cell's edge, where it averaged the two cells.
#[test]
fn worlds_without_scene_render_as_before() {
    let phys = |t: &str| format!("{t}\n[optics]\nwater = \"silty-cave\"\nsnow_per_m3 = 300.0\nshadows = false\n");
    let got = [
        frames_hash(&load(TANK_V1)),
        frames_hash(&load(SLOPES_V1)),
        frames_hash(&load(HEIGHTMAP)),
        frames_hash(&load(&phys(TANK_V1))),
        frames_hash(&load(&phys(HEIGHTMAP))),
    ];
    let want: [u64; 5] =
        [4193277966978752173, 11821581516486995045, 11195593520114545594, 1523288235251503953, 1593036293636334743];
    assert_eq!(got, want);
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

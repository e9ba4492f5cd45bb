//! The physical camera model (docs/rendering.md): reductions to closed forms, the
//! exponential law, backscatter, the exact mask and determinism.

use cavepi_core::frames::{Euler, Pinhole, Vec3};
use cavepi_sim::optics::{preset, Optics, Spotlight};
use cavepi_sim::render::{render, render_down, render_physical, BodyView, CameraPose, Motion, Shading};
use cavepi_sim::sensors::CameraParams;
use cavepi_sim::world::{World, WorldSpec};

/// A rope along north under the start, on a flat floor `depth_m` deep; `optics` appended.
fn world(depth_m: f64, optics: &str) -> World {
    let text = format!(
        "name = \"t\"\n[water]\ndepth_m = {depth_m}\n[floor]\nkind = \"flat\"\ncolor_rgb = [150, 140, 120]\n\
         [caveline]\npoints_m = [[-30.0, 0.0], [30.0, 0.0]]\ndiameter_m = 0.04\n[vehicle]\nstart_m = [0.0, 0.0, 0.2]\n\
         [mission]\ntarget_depth_m = 0.2\nduration_s = 10.0\n{optics}"
    );
    World::new(WorldSpec::from_toml(&text, "test").unwrap())
}

/// A model with nothing in the water: no attenuation, no backscatter, no lights, uniform
/// daylight, no vignetting, no snow.
fn clear() -> Optics {
    Optics {
        beta_d_per_m: [0.0; 3],
        beta_b_per_m: [0.0; 3],
        kd_per_m: [0.0; 3],
        daylight: 1.0,
        lights_on: false,
        vignetting: 0.0,
        snow_per_m3: 0.0,
        ..preset("tank").unwrap()
    }
}

fn view_at(n: f64, e: f64, d: f64) -> BodyView {
    BodyView::down(&CameraParams::default(), Vec3::new(n, e, d), Euler::new(0.0, 0.0, 0.0))
}

fn px(img: &cavepi_core::messages::RgbImage, u: usize, v: usize) -> [u8; 3] {
    let k = 3 * (v * img.width as usize + u);
    [img.data[k], img.data[k + 1], img.data[k + 2]]
}

/// Zero attenuation and uniform daylight: every floor pixel is its albedo, exactly
/// (255 gain exposure rho E0 with E0 = 1): plain shading of the base colour.
#[test]
fn uniform_light_reduces_to_the_albedo() {
    let w = world(1.5, "");
    let cam = Pinhole::from_hfov(160, 120, 1.396);
    let out = render_physical(&w, &cam, &view_at(0.0, 0.5, 0.4), &clear(), None, None);
    let mut floor = 0;
    for v in 0..120 {
        for u in 0..160 {
            if out.rope_mask.get(u as u32, v as u32) == 0 {
                assert_eq!(px(&out.image, u, v), [150, 140, 120], "pixel {u},{v}");
                floor += 1;
            }
        }
    }
    assert!(floor > 15_000);
}

/// One light at the camera, no water: the floor is Lambert shading from a point source,
/// 255 rho I cos(theta) / d^2, to rounding.
#[test]
fn a_light_at_the_camera_is_lambert_over_range_squared() {
    let w = world(1.5, "");
    let mount = CameraParams::default();
    let intensity = 0.9;
    let o = Optics {
        daylight: 0.0,
        lights_on: true,
        lights: vec![Spotlight {
            pos_body_m: mount.pos_body_m,
            dir_body: [0.0, 0.0, 1.0],
            half_angle_deg: 89.0,
            falloff_exp: 0.0,
            intensity,
        }],
        ..clear()
    };
    let cam = Pinhole::from_hfov(160, 120, 1.396);
    let view = view_at(0.0, 0.6, 0.4);
    let out = render_physical(&w, &cam, &view, &o, None, None);
    let c = view.camera_pose().pos_ned_m;
    let h = 1.5 - c.z;
    let mut checked = 0;
    for v in (0..120).step_by(7) {
        for u in (0..160).step_by(7) {
            if out.rope_mask.get(u as u32, v as u32) > 0 {
                continue;
            }
            let d = cam.ray(u as f64 + 0.5, v as f64 + 0.5).normalize();
            let (range, cos_t) = (h / d.z, d.z);
            for (ch, rho) in [150.0, 140.0, 120.0].iter().enumerate() {
                let want = rho * intensity * cos_t / (range * range);
                let got = px(&out.image, u, v)[ch] as f64;
                assert!((got - want.min(255.0)).abs() <= 0.51, "pixel {u},{v} ch {ch}: {got} vs {want}");
            }
            checked += 1;
        }
    }
    assert!(checked > 300);
}

/// Mean red over the rope pixels and over the floor pixels 45 to 70 rows from the centre
/// (in the central columns).
fn rope_and_floor_red(out: &cavepi_sim::render::Render) -> (f64, f64) {
    let (w, h) = (out.image.width as usize, out.image.height as usize);
    let (mut rope, mut nr, mut floor, mut nf) = (0.0, 0, 0.0, 0);
    for v in 0..h {
        for u in w / 4..3 * w / 4 {
            let r = px(&out.image, u, v)[0] as f64;
            if out.rope_mask.get(u as u32, v as u32) > 0 {
                rope += r;
                nr += 1;
            } else if (45.0..70.0).contains(&(v as f64 - h as f64 / 2.0).abs()) {
                floor += r;
                nf += 1;
            }
        }
    }
    assert!(nr > 50 && nf > 50, "{nr} {nf}");
    (rope / nr as f64, floor / nf as f64)
}

/// The rope's contrast against the floor falls with range as exp(-beta_D r): the ambient
/// backscatter adds the same veil to both and cancels in the difference.
#[test]
fn rope_contrast_falls_exponentially_with_range() {
    let beta = 0.5;
    let o = Optics {
        beta_d_per_m: [beta; 3],
        beta_b_per_m: [0.2; 3],
        b_inf_rgb: [0.1, 0.1, 0.1],
        full_well_e: 1e6,
        ..clear()
    };
    let w = world(3.0, "");
    // a narrow camera, so every pixel sees about the same range
    let cam = Pinhole::from_hfov(320, 240, 0.35);
    let mount_z = CameraParams::default().pos_body_m[2];
    let mut contrast = Vec::new();
    for alt in [0.6, 1.2, 2.0] {
        let out = render_physical(&w, &cam, &view_at(0.0, 0.0, 3.0 - alt - mount_z), &o, None, None);
        let (r, f) = rope_and_floor_red(&out);
        contrast.push((alt, r - f));
    }
    for k in 1..contrast.len() {
        let (a0, c0) = contrast[0];
        let (a, c) = contrast[k];
        let want = (-beta * (a - a0)).exp();
        let got = c / c0;
        assert!((got / want - 1.0).abs() < 0.05, "contrast ratio {got:.4} vs exp law {want:.4} ({contrast:?})");
    }
}

/// Backscatter rises with beta_B: the mean brightness of deep open water grows with it, in
/// every channel, with daylight and with the lights alone.
#[test]
fn backscatter_rises_with_turbidity() {
    let w = world(40.0, "");
    let cam = Pinhole::from_hfov(96, 72, 1.396);
    for daylight in [0.0, 0.5] {
        let mut prev = [-1.0; 3];
        for b in [0.02, 0.1, 0.3, 0.8] {
            let o = Optics {
                daylight,
                lights_on: true,
                lights: cavepi_sim::optics::default_lights(),
                beta_d_per_m: [0.3, 0.2, 0.2],
                beta_b_per_m: [b; 3],
                b_inf_rgb: [0.1, 0.2, 0.2],
                ..clear()
            };
            let out = render_physical(&w, &cam, &view_at(0.0, 3.0, 1.0), &o, None, None);
            let mut mean = [0.0; 3];
            for p in out.image.data.chunks(3) {
                (0..3).for_each(|c| mean[c] += p[c] as f64);
            }
            for c in 0..3 {
                mean[c] /= (96 * 72) as f64;
                assert!(mean[c] > prev[c], "daylight {daylight} beta_B {b} ch {c}: {} <= {}", mean[c], prev[c]);
            }
            prev = mean;
        }
    }
}

/// The mask is exactly the rope's primary-ray hits, with the whole model on (snow, blur,
/// noise): the same set as the simple renderer's at the mid-exposure pose, and the same as
/// a brute-force test of every pixel against every capsule.
#[test]
fn mask_is_the_rope_primary_hits() {
    let w = world(1.5, "");
    let o = Optics { snow_per_m3: 3000.0, blur_subframes: 5, ..preset("silty-cave").unwrap() };
    let cam = Pinhole::from_hfov(200, 150, 1.396);
    let view = BodyView::down(&CameraParams::default(), Vec3::new(0.3, 0.1, 0.5), Euler::new(0.05, -0.04, 0.4));
    let motion = Motion { vel_ned_mps: [0.3, 0.1, 0.0], rates_body_rps: [0.0, 0.0, 0.5] };
    let phys = render_physical(&w, &cam, &view, &o, Some(&motion), Some(9));
    let simple = render(&w, &cam, &view.camera_pose(), &Shading::default(), None);
    assert_eq!(phys.rope_mask.data, simple.rope_mask.data);
    let pose = view.camera_pose();
    let (a, b) = w.caveline.segment(0);
    let (a, b) = (Vec3::new(a[0], a[1], a[2]), Vec3::new(b[0], b[1], b[2]));
    let mut n = 0;
    for v in 0..150u32 {
        for u in 0..200u32 {
            let d = (pose.rot_opt_to_ned * cam.ray(u as f64 + 0.5, v as f64 + 0.5)).normalize();
            // the rope is the nearest surface exactly where the ray passes within its radius
            // of the axis before reaching the floor
            let first = cavepi_sim::render::first_hit(&w, &pose.pos_ned_m, &d).unwrap();
            let p = pose.pos_ned_m + d * first;
            let ab = b - a;
            let t = ((p - a).dot(&ab) / ab.dot(&ab)).clamp(0.0, 1.0);
            let on_rope = (p - (a + ab * t)).norm() < w.caveline.radius_m + 1e-9;
            assert_eq!(phys.rope_mask.get(u, v) > 0, on_rope, "pixel {u},{v}");
            n += on_rope as usize;
        }
    }
    assert!(n > 500, "{n}");
    // and the image is not the simple one
    assert_ne!(phys.image.data, simple.image.data);
}

/// The same seed gives the same bytes whatever the thread count; another seed does not.
#[test]
fn deterministic_for_a_seed_and_any_thread_count() {
    let w = world(2.0, "");
    let o = Optics { snow_per_m3: 1000.0, blur_subframes: 3, ..preset("coastal").unwrap() };
    let cam = Pinhole::from_hfov(160, 120, 1.396);
    let motion = Motion { vel_ned_mps: [0.2, 0.0, 0.0], rates_body_rps: [0.0, 0.0, 0.3] };
    let go = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| render_physical(&w, &cam, &view_at(0.0, 0.1, 0.5), &o, Some(&motion), Some(seed)))
    };
    let (a, b, c) = (go(1, 5), go(2, 5), go(2, 6));
    assert_eq!(a.image.data, b.image.data);
    assert_eq!(a.rope_mask.data, b.rope_mask.data);
    assert_ne!(a.image.data, c.image.data);
}

/// The hook: a world with `[optics]` renders physically through `render` and `render_down`,
/// and a world without keeps the simple shading.
#[test]
fn world_optics_table_switches_the_model() {
    let plain = world(1.5, "");
    let phys = world(1.5, "[optics]\nwater = \"silty-cave\"\nsnow_per_m3 = 500.0\n");
    let cam = CameraParams::default();
    let body = Vec3::new(0.0, 0.1, 0.4);
    let att = Euler::new(0.0, 0.0, 0.2);
    let a = render_down(&plain, &cam, body, att, Some(3));
    let b = render_down(&phys, &cam, body, att, Some(3));
    let direct = render_physical(
        &phys,
        &cam.pinhole(),
        &BodyView::down(&cam, body, att),
        phys.optics.as_ref().unwrap(),
        None,
        Some(3),
    );
    assert_eq!(b.image.data, direct.image.data);
    assert_eq!(a.rope_mask.data, b.rope_mask.data);
    // the cave is dark away from the lights: much darker than the simple shading on average
    let mean = |d: &[u8]| d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
    assert!(mean(&b.image.data) < 0.8 * mean(&a.image.data), "{} vs {}", mean(&b.image.data), mean(&a.image.data));
    let pose = CameraPose {
        pos_ned_m: body + att.rot_body_to_ned() * Vec3::from(cam.pos_body_m),
        rot_opt_to_ned: att.rot_body_to_ned(),
    };
    let via_render = render(&phys, &cam.pinhole(), &pose, &Shading::default(), Some(3));
    assert_eq!(via_render.image.data, b.image.data);
}

/// A rope 0.7 m above the floor and one lamp 0.3 m east of the camera: the rope's shadow lies
/// on the floor where the lamp-rope-floor line puts it, dark, and nothing else changes
/// (`shadows = false` gives the same image outside that band, and the same mask).
#[test]
fn the_rope_shadows_the_floor_where_the_geometry_says() {
    let text = "name = \"t\"\n[water]\ndepth_m = 1.5\n[floor]\nkind = \"flat\"\ncolor_rgb = [150, 140, 120]\n\
        [caveline]\npoints_m = [[-30.0, 0.0, 0.8], [30.0, 0.0, 0.8]]\ndiameter_m = 0.04\n[vehicle]\n\
        start_m = [0.0, 0.0, 0.2]\n[mission]\ntarget_depth_m = 0.2\nduration_s = 10.0\n";
    let w = World::new(WorldSpec::from_toml(text, "test").unwrap());
    let mount = CameraParams::default();
    let lamp_body = [mount.pos_body_m[0], mount.pos_body_m[1] + 0.3, mount.pos_body_m[2]];
    let on = Optics {
        daylight: 0.0,
        lights_on: true,
        lights: vec![Spotlight {
            pos_body_m: lamp_body,
            dir_body: [0.0, 0.0, 1.0],
            half_angle_deg: 70.0,
            falloff_exp: 0.0,
            intensity: 1.0,
        }],
        ..clear()
    };
    let off = Optics { shadows: false, ..on.clone() };
    let cam = Pinhole::from_hfov(160, 120, 1.396);
    let view = view_at(0.0, 0.0, 0.1);
    let (a, b) =
        (render_physical(&w, &cam, &view, &on, None, None), render_physical(&w, &cam, &view, &off, None, None));
    assert_eq!(a.rope_mask.data, b.rope_mask.data);
    let c = view.camera_pose().pos_ned_m;
    let lamp = c + Vec3::new(0.0, 0.3, 0.0);
    // where the lamp's ray past the rope's axis meets the floor: e = 0.3 - 0.3 (1.5 - z_l) / (0.8 - z_l)
    let k = (1.5 - lamp.z) / (0.8 - lamp.z);
    let shadow_e = 0.3 - 0.3 * k;
    let half_width = 0.02 * k;
    let (mut dark, mut same) = (0, 0);
    for v in 0..120 {
        for u in 0..160 {
            if a.rope_mask.get(u, v) > 0 {
                continue;
            }
            let d = view.camera_pose().rot_opt_to_ned * cam.ray(u as f64 + 0.5, v as f64 + 0.5);
            let p = c + d * ((1.5 - c.z) / d.z);
            let (pa, pb) = (px(&a.image, u as usize, v as usize), px(&b.image, u as usize, v as usize));
            let off_axis = (p.y - shadow_e).abs();
            if off_axis < 0.5 * half_width {
                assert!(
                    pa[0] as f64 <= 0.2 * pb[0] as f64 + 1.0,
                    "pixel {u},{v} (e {:.3}) should be in shadow: {pa:?} vs {pb:?}",
                    p.y
                );
                dark += 1;
            } else if off_axis > 2.5 * half_width {
                assert_eq!(pa, pb, "pixel {u},{v} (e {:.3}) is outside the shadow", p.y);
                same += 1;
            }
        }
    }
    assert!(dark > 100 && same > 10_000, "dark {dark}, same {same}");
}

/// Radial distortion: each output pixel shows what the undistorted ray through it hits (the
/// mask against a brute-force primary-ray test of that ray), a straight rope off-centre bends,
/// and `distort` and `undistort` invert each other.
#[test]
fn lens_distortion_maps_each_pixel_to_its_undistorted_ray() {
    use cavepi_sim::optics::{distort, undistort};
    let k = [-0.22, 0.04];
    for x in [[0.0, 0.0], [0.3, -0.2], [0.8, 0.6], [-0.9, 0.1]] {
        let back = distort(k, undistort(k, x).unwrap());
        assert!((back[0] - x[0]).abs() < 1e-9 && (back[1] - x[1]).abs() < 1e-9);
    }
    let w = world(1.5, "");
    let cam = Pinhole::from_hfov(160, 120, 1.396);
    let view = view_at(0.0, 0.45, 0.4); // the rope runs north, left of the image centre
    let lensed = Optics { distortion_k: k, ..preset("tank").unwrap() };
    let out = render_physical(&w, &cam, &view, &lensed, None, None);
    let pose = view.camera_pose();
    let (mut agree, mut rope) = (0, 0);
    for v in 0..120u32 {
        for u in 0..160u32 {
            let x = [(u as f64 + 0.5 - cam.cx_px) / cam.fx_px, (v as f64 + 0.5 - cam.cy_px) / cam.fy_px];
            let xu = undistort(k, x).unwrap();
            let d = (pose.rot_opt_to_ned * Vec3::new(xu[0], xu[1], 1.0)).normalize();
            let truth = cavepi_sim::render::first_hit_class(&w, &pose.pos_ned_m, &d) == 1;
            let got = out.rope_mask.get(u, v) > 0;
            agree += (truth == got) as usize;
            rope += got as usize;
        }
    }
    assert!(rope > 300, "rope pixels {rope}");
    // nearest-pixel sampling of the pinhole render: disagreement only along the rope's edges
    assert!(agree as f64 >= 0.99 * 19_200.0, "{agree} of 19200 pixels agree with their undistorted rays");
    // barrel distortion bends the straight rope (it crosses the image along u, the vehicle's
    // forward axis): the image edges are pulled in towards the centre more than the middle
    let off_centre = |u: u32| {
        let vs: Vec<u32> = (0..120).filter(|&v| out.rope_mask.get(u, v) > 0).collect();
        assert!(!vs.is_empty(), "the rope crosses column {u}");
        (vs.iter().sum::<u32>() as f64 / vs.len() as f64 - cam.cy_px).abs()
    };
    let (left, mid, right) = (off_centre(3), off_centre(80), off_centre(156));
    assert!(mid > left + 2.0 && mid > right + 2.0, "rope off the centre row: left {left}, middle {mid}, right {right}");
    let pinhole = render_physical(&w, &cam, &view, &preset("tank").unwrap(), None, None);
    assert_ne!(pinhole.rope_mask.data, out.rope_mask.data);
}

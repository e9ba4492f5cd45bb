//! Peer test against OpenCV: the same masks through `tests/peers/opencv_contours.py`
//! (cv2.Canny -> cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_SIMPLE) -> sort -> polyfit
//! -> moments, exactly the reference `postprocess` after the mask) and through this crate.
//!
//! The masks imitate what the twin's segmenter produces: hard-edged (not anti-aliased)
//! rope bands 6-30 px wide along straight lines, polylines with 90 and 120 degree corners,
//! arcs, rope ends inside the image, two ropes, a rope across an image corner, and tiny
//! specks; two thresholded-texture masks (blobs, holes, islands in holes, one-pixel necks)
//! stress the border follower. A few smooth grey images check Canny alone away from the
//! 0/255 case.
//!
//! Compared, all exactly unless stated: Canny edge maps pixel by pixel; contour counts;
//! contour point lists (same start point, direction and order); the external contours of
//! each mask itself (no Canny), in OpenCV's unsorted order; bounding boxes; point counts;
//! centroids within 1 px (cv2.moments when m00 != 0, else the point mean, which is this
//! crate's documented fallback where the reference drops the centroid); fitted segments
//! within 1 px at their endpoints. Vertical contours (all x equal) are excluded from the
//! segment comparison: np.polyfit is rank deficient there and this crate returns the
//! vertical segment instead (documented in `linefit`); for them the test checks that our
//! segment is that vertical segment. (A vertical edge traced out and back has only 2
//! simple-chain points, so in practice no vertical contour reaches the 5-point fit.)
//!
//! Against opencv-python-headless 5.1.0 every comparison is exact, point lists
//! included, so nothing is tolerated beyond floating-point rounding of the fits and
//! centroids; the test fails on any difference and lists them.
//!
//! The speck filter (`remove_small_regions`, 8-connected regions under 60 px cleared) is
//! compared pixel by pixel with `cv2.connectedComponentsWithStats(connectivity=8)` on every
//! mask.
//!
//! Python: `CAVEPI_PYTHON`, else `<workspace>/.venv/bin/python`, else `python3`. No Python,
//! Python without cv2/numpy, or a `CAVEPI_PYTHON` that cannot be run: the test fails, saying
//! how to install them.

use cavepi_core::messages::GrayImage;
use cavepi_core::rng::Rng;
use cavepi_perception::pipeline::remove_small_regions;
use cavepi_perception::{canny, find_external_contours, sorted_edge_contours, summarise_contour, ContourConfig};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The speck filter's threshold in the comparison, px.
const SPECK_MIN_PX: usize = 60;

const W: u32 = 640;
const H: u32 = 480;

/// A mask being drawn.
struct Canvas {
    img: GrayImage,
}

impl Canvas {
    fn new() -> Self {
        Self { img: GrayImage::new(W, H) }
    }

    /// Fills every pixel whose centre is within `half` of the segment a-b (round caps).
    fn band(&mut self, a: [f64; 2], b: [f64; 2], half: f64) {
        let (x0, x1) = (a[0].min(b[0]) - half - 1.0, a[0].max(b[0]) + half + 1.0);
        let (y0, y1) = (a[1].min(b[1]) - half - 1.0, a[1].max(b[1]) + half + 1.0);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = (dx * dx + dy * dy).max(1e-12);
        for y in (y0.floor().max(0.0) as u32)..=(y1.ceil().min(H as f64 - 1.0).max(0.0) as u32) {
            for x in (x0.floor().max(0.0) as u32)..=(x1.ceil().min(W as f64 - 1.0).max(0.0) as u32) {
                let (px, py) = (x as f64 - a[0], y as f64 - a[1]);
                let t = ((px * dx + py * dy) / len2).clamp(0.0, 1.0);
                let (ex, ey) = (px - t * dx, py - t * dy);
                if ex * ex + ey * ey <= half * half {
                    self.img.data[(y * W + x) as usize] = 255;
                }
            }
        }
    }

    fn polyline(&mut self, pts: &[[f64; 2]], half: f64) {
        for p in pts.windows(2) {
            self.band(p[0], p[1], half);
        }
    }

    /// An arc of radius `r` about `c` from angle `a0` to `a1` (rad), as short chords.
    fn arc(&mut self, c: [f64; 2], r: f64, a0: f64, a1: f64, half: f64) {
        let n = 48;
        let pts: Vec<[f64; 2]> = (0..=n)
            .map(|i| {
                let a = a0 + (a1 - a0) * i as f64 / n as f64;
                [c[0] + r * a.cos(), c[1] + r * a.sin()]
            })
            .collect();
        self.polyline(&pts, half);
    }

    /// A small filled square speck of side `s` at (x, y).
    fn speck(&mut self, x: u32, y: u32, s: u32) {
        for yy in y..(y + s).min(H) {
            for xx in x..(x + s).min(W) {
                self.img.data[(yy * W + xx) as usize] = 255;
            }
        }
    }
}

/// A polyline from `start` heading `dir0` (rad) turning by `turn` (rad) every `leg` px.
fn zigzag(start: [f64; 2], dir0: f64, turn: f64, leg: f64, n: usize) -> Vec<[f64; 2]> {
    let mut pts = vec![start];
    let (mut p, mut d) = (start, dir0);
    for i in 0..n {
        p = [p[0] + leg * d.cos(), p[1] + leg * d.sin()];
        pts.push(p);
        d += if i % 2 == 0 { turn } else { -turn };
    }
    pts
}

/// The test masks, named so that sorting by name keeps them in generation order.
fn masks() -> Vec<(String, GrayImage)> {
    use std::f64::consts::PI;
    let mut out = Vec::new();
    let mut rng = Rng::new(2024, 7);
    let push = |out: &mut Vec<(String, GrayImage)>, kind: &str, c: Canvas| {
        let name = format!("m{:02}_{kind}.pgm", out.len());
        out.push((name, c.img));
    };
    // Straight ropes across the image, including exactly vertical and horizontal ones.
    for (i, ang) in [90.0f64, 0.0, 30.0, 63.0, 112.0, 151.0].iter().enumerate() {
        let mut c = Canvas::new();
        let a = ang.to_radians();
        let ctr = [320.0 + 17.0 * i as f64, 240.0 - 9.0 * i as f64];
        let d = [a.cos() * 900.0, a.sin() * 900.0];
        c.band([ctr[0] - d[0], ctr[1] - d[1]], [ctr[0] + d[0], ctr[1] + d[1]], 3.0 + 2.5 * i as f64);
        push(&mut out, "straight", c);
    }
    // Polylines with 90 degree corners.
    for i in 0..4 {
        let mut c = Canvas::new();
        let start = [-20.0 + 30.0 * i as f64, 60.0 + 50.0 * i as f64];
        let pts = zigzag(start, 0.2 * i as f64, PI / 2.0, 170.0 + 20.0 * i as f64, 5);
        c.polyline(&pts, 4.0 + 3.0 * i as f64);
        push(&mut out, "corner90", c);
    }
    // Polylines with 120 degree corners (60 degree turns).
    for i in 0..4 {
        let mut c = Canvas::new();
        let start = [-30.0, 420.0 - 80.0 * i as f64];
        let pts = zigzag(start, -0.4 + 0.15 * i as f64, PI / 3.0, 160.0, 6);
        c.polyline(&pts, 3.0 + 4.0 * i as f64);
        push(&mut out, "corner120", c);
    }
    // Arcs, some leaving the image.
    for i in 0..4 {
        let mut c = Canvas::new();
        let ctr = [320.0 + 60.0 * i as f64, 300.0 - 40.0 * i as f64];
        c.arc(ctr, 150.0 + 60.0 * i as f64, -0.3 - 0.5 * i as f64, 2.2 + 0.4 * i as f64, 3.5 + 3.0 * i as f64);
        push(&mut out, "arc", c);
    }
    // Rope ends inside the image.
    for i in 0..4 {
        let mut c = Canvas::new();
        let end = [200.0 + 70.0 * i as f64, 150.0 + 50.0 * i as f64];
        let a = (20.0 + 50.0 * i as f64).to_radians();
        c.band(end, [end[0] + 900.0 * a.cos(), end[1] + 900.0 * a.sin()], 5.0 + 2.0 * i as f64);
        if i % 2 == 1 {
            c.band([end[0] - 150.0, end[1] + 10.0], [end[0] - 40.0, end[1] - 30.0], 4.0);
        }
        push(&mut out, "end", c);
    }
    // Two ropes: crossing, parallel, T-junction, far apart.
    for i in 0..4 {
        let mut c = Canvas::new();
        match i {
            0 => {
                c.band([-10.0, 100.0], [650.0, 380.0], 6.0);
                c.band([100.0, 490.0], [520.0, -10.0], 9.0);
            }
            1 => {
                c.band([-10.0, 150.0], [650.0, 200.0], 5.0);
                c.band([-10.0, 300.0], [650.0, 350.0], 8.0);
            }
            2 => {
                c.band([320.0, -10.0], [320.0, 490.0], 7.0);
                c.band([320.0, 240.0], [650.0, 300.0], 5.0);
            }
            _ => {
                c.polyline(&[[-10.0, 50.0], [200.0, 120.0], [180.0, 490.0]], 4.0);
                c.arc([640.0, 480.0], 200.0, PI, 1.5 * PI, 10.0);
            }
        }
        push(&mut out, "two", c);
    }
    // Ropes across image corners.
    for i in 0..3 {
        let mut c = Canvas::new();
        let (a, b) = match i {
            0 => ([-10.0, 60.0], [80.0, -10.0]),
            1 => ([560.0, 490.0], [650.0, 400.0]),
            _ => ([600.0, -10.0], [650.0, 30.0]),
        };
        c.band(a, b, 6.0 + 4.0 * i as f64);
        push(&mut out, "corner", c);
    }
    // Tiny specks, alone and next to a rope.
    for i in 0..3 {
        let mut c = Canvas::new();
        for k in 0..25 {
            let x = (rng.uniform() * (W - 4) as f64) as u32;
            let y = (rng.uniform() * (H - 4) as f64) as u32;
            c.speck(x, y, 1 + (k % 3) as u32);
        }
        c.speck(0, 0, 1);
        c.speck(W - 2, H - 2, 2);
        if i > 0 {
            c.band([-10.0, 200.0 + 30.0 * i as f64], [650.0, 260.0], 4.0 * i as f64);
        }
        push(&mut out, "specks", c);
    }
    // Not rope-like, but a stress test of the border follower: thresholded texture (blobs
    // with holes, islands in holes, one-pixel necks, objects on the image border).
    for (seed, level) in [(5u64, 128u8), (6, 170)] {
        let mut c = Canvas::new();
        for (o, v) in c.img.data.iter_mut().zip(texture(seed).data) {
            *o = if v > level { 255 } else { 0 };
        }
        push(&mut out, "blobs", c);
    }
    // Random ropes: seeded polylines of random width.
    for _ in 0..4 {
        let mut c = Canvas::new();
        let mut pts = vec![[rng.uniform() * 640.0, -15.0]];
        for _ in 0..4 {
            pts.push([rng.uniform() * 700.0 - 30.0, rng.uniform() * 540.0 - 30.0]);
        }
        c.polyline(&pts, 3.0 + rng.uniform() * 12.0);
        push(&mut out, "random", c);
    }
    out
}

/// Smooth grey images (Canny only): sinusoid patterns and a blob, plus a box-blurred
/// seeded texture, all rounded to 8 bits, with gradients on both sides of the thresholds.
fn grey_images() -> Vec<(String, GrayImage)> {
    let mut out = Vec::new();
    for k in 0..3 {
        let mut img = GrayImage::new(W, H);
        for y in 0..H {
            for x in 0..W {
                let (xf, yf) = (x as f64, y as f64);
                let v = 128.0
                    + 90.0 * ((xf / 3.5 + yf * k as f64 / 7.0).sin() * (yf / (6.0 + k as f64)).cos())
                    + 40.0 * (-((xf - 300.0).powi(2) + (yf - 200.0).powi(2)) / 4000.0).exp()
                    + 0.05 * xf * k as f64;
                img.data[(y * W + x) as usize] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
        out.push((format!("grey_{k}.pgm"), img));
    }
    let img = texture(99);
    out.push(("grey_texture.pgm".to_string(), img));
    out
}

/// Box-blurred (7x7) seeded uniform noise with its contrast stretched 4x: a grey texture
/// with edges everywhere, and, thresholded, a mask full of blobs, holes and islands.
fn texture(seed: u64) -> GrayImage {
    let mut rng = Rng::new(seed, 3);
    let noise: Vec<f64> = (0..W * H).map(|_| rng.uniform() * 255.0).collect();
    let r = 3i64;
    let mut img = GrayImage::new(W, H);
    for y in 0..H as i64 {
        for x in 0..W as i64 {
            let (mut sum, mut n) = (0.0, 0.0);
            for yy in (y - r).max(0)..=(y + r).min(H as i64 - 1) {
                for xx in (x - r).max(0)..=(x + r).min(W as i64 - 1) {
                    sum += noise[(yy * W as i64 + xx) as usize];
                    n += 1.0;
                }
            }
            let v = 128.0 + 4.0 * (sum / n - 128.0);
            img.data[(y * W as i64 + x) as usize] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    img
}

fn write_pgm(path: &Path, img: &GrayImage) {
    let mut bytes = format!("P5\n{} {}\n255\n", img.width, img.height).into_bytes();
    bytes.extend_from_slice(&img.data);
    std::fs::write(path, bytes).expect("write pgm");
}

fn read_pgm(path: &Path) -> GrayImage {
    let bytes = std::fs::read(path).expect("read pgm");
    let mut fields = Vec::new();
    let mut pos = 0;
    while fields.len() < 4 {
        while bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        fields.push(String::from_utf8_lossy(&bytes[start..pos]).to_string());
    }
    let (w, h): (u32, u32) = (fields[1].parse().unwrap(), fields[2].parse().unwrap());
    let data = bytes[pos + 1..pos + 1 + (w * h) as usize].to_vec();
    GrayImage { width: w, height: h, data }
}

fn workspace_root() -> PathBuf {
    cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR"))
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

fn pt_list(v: &Value) -> Vec<[i32; 2]> {
    v.as_array().unwrap().iter().map(|p| [p[0].as_i64().unwrap() as i32, p[1].as_i64().unwrap() as i32]).collect()
}

#[test]
#[ignore = "peer: OpenCV (Python); the test script runs it with --release -- --include-ignored"]
fn matches_opencv_postprocess() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cv2, numpy", "numpy opencv-python-headless");

    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    let dir = std::env::temp_dir().join(format!("cavepi-perception-peer-{}-{nanos}", std::process::id()));
    let (inp, edges_dir, specks_dir) = (dir.join("in"), dir.join("edges"), dir.join("specks"));
    for d in [&inp, &edges_dir, &specks_dir] {
        std::fs::create_dir_all(d).unwrap();
    }
    let masks = masks();
    let greys = grey_images();
    assert!(masks.len() >= 30);
    for (name, img) in masks.iter().chain(&greys) {
        write_pgm(&inp.join(name), img);
    }

    let script = workspace_root().join("tests/peers/opencv_contours.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&inp)
        .arg("--edges-out")
        .arg(&edges_dir)
        .arg("--specks-out")
        .arg(&specks_dir)
        .arg("--speck-min")
        .arg(SPECK_MIN_PX.to_string())
        .output()
        .expect("run peer script");
    assert!(out.status.success(), "peer failed: {}", String::from_utf8_lossy(&out.stderr));
    let doc: Value = serde_json::from_slice(&out.stdout).expect("peer JSON");
    eprintln!("peer versions: {}", doc["versions"]);
    let peer_images = doc["images"].as_array().unwrap();
    assert_eq!(peer_images.len(), masks.len() + greys.len());

    let cfg = ContourConfig::default();
    let mut failures: Vec<String> = Vec::new();
    let (mut n_contours, mut exact_points, mut n_mask_contours) = (0usize, 0usize, 0usize);
    let (mut n_segments, mut n_vertical, mut n_zero_area) = (0usize, 0usize, 0usize);
    let mut n_speck_px = 0usize;

    // Smooth grey images: edge maps only.
    for (name, img) in &greys {
        let ours = canny(img, cfg.canny_low, cfg.canny_high);
        let theirs = read_pgm(&edges_dir.join(name));
        let diff = ours.data.iter().zip(&theirs.data).filter(|(a, b)| a != b).count();
        let on = theirs.data.iter().filter(|v| **v != 0).count();
        eprintln!("{name}: {on} OpenCV edge pixels, {diff} differ");
        if diff != 0 {
            failures.push(format!("{name}: Canny differs at {diff} of {on} edge pixels"));
        }
    }

    for (name, mask) in &masks {
        let peer = peer_images.iter().find(|p| p["name"] == name.as_str()).expect("peer image");
        let ours_edges = canny(mask, cfg.canny_low, cfg.canny_high);
        let theirs_edges = read_pgm(&edges_dir.join(name));
        let diff = ours_edges.data.iter().zip(&theirs_edges.data).filter(|(a, b)| a != b).count();
        if diff != 0 {
            failures.push(format!("{name}: Canny differs at {diff} pixels"));
        }
        // The speck filter against connectedComponentsWithStats.
        let mut ours_clean = mask.clone();
        remove_small_regions(&mut ours_clean, SPECK_MIN_PX, 0.0);
        let theirs_clean = read_pgm(&specks_dir.join(name));
        let cleared = mask.data.iter().zip(&theirs_clean.data).filter(|(a, b)| a != b).count();
        n_speck_px += cleared;
        let diff = ours_clean.data.iter().zip(&theirs_clean.data).filter(|(a, b)| a != b).count();
        if diff != 0 {
            failures.push(format!("{name}: speck filter differs at {diff} pixels ({cleared} cleared by OpenCV)"));
        }
        // Contours of OpenCV's own edge map too, to separate tracer from Canny errors.
        let on_their_edges = find_external_contours(&theirs_edges);

        // The border follower straight on the mask (filled regions, holes, islands).
        let ours_mask: Vec<Vec<[i32; 2]>> = find_external_contours(mask).into_iter().map(|c| c.points).collect();
        let theirs_mask: Vec<Vec<[i32; 2]>> = peer["mask_contours"].as_array().unwrap().iter().map(pt_list).collect();
        n_mask_contours += theirs_mask.len();
        if ours_mask != theirs_mask {
            let same = ours_mask.iter().zip(&theirs_mask).filter(|(a, b)| a == b).count();
            failures.push(format!(
                "{name}: mask contours differ: {} vs {} contours, {same} identical",
                ours_mask.len(),
                theirs_mask.len()
            ));
        }

        let ours = sorted_edge_contours(mask, &cfg);
        let pcs = peer["contours"].as_array().unwrap();
        if ours.len() != pcs.len() {
            failures.push(format!("{name}: {} contours, OpenCV {}", ours.len(), pcs.len()));
            continue;
        }
        if on_their_edges.len() != pcs.len() {
            failures.push(format!("{name}: tracer on OpenCV edges gives {}", on_their_edges.len()));
        }
        let mut centroids_ref = 0;
        for (i, (c, pc)) in ours.iter().zip(pcs).enumerate() {
            n_contours += 1;
            let ppts = pt_list(&pc["points"]);
            if c.points == ppts {
                exact_points += 1;
            } else {
                failures.push(format!(
                    "{name}[{i}]: points differ ({} vs {}): ours {:?}.. theirs {:?}..",
                    c.points.len(),
                    ppts.len(),
                    &c.points[..c.points.len().min(4)],
                    &ppts[..ppts.len().min(4)]
                ));
            }
            let s = summarise_contour(c, cfg.min_fit_points);
            let bbox: Vec<i32> = pc["bbox"].as_array().unwrap().iter().map(|v| v.as_i64().unwrap() as i32).collect();
            if s.bbox_px.to_vec() != bbox {
                failures.push(format!("{name}[{i}]: bbox {:?} vs {bbox:?}", s.bbox_px));
            }
            if s.n_points != ppts.len() {
                failures.push(format!("{name}[{i}]: n_points {} vs {}", s.n_points, ppts.len()));
            }
            let want = if pc["centroid_moments"].is_null() {
                n_zero_area += 1;
                &pc["centroid_mean"]
            } else {
                centroids_ref += 1;
                &pc["centroid_moments"]
            };
            let (dx, dy) = (s.centroid_px[0] - f(&want[0]), s.centroid_px[1] - f(&want[1]));
            if dx.abs() > 1.0 || dy.abs() > 1.0 {
                failures.push(format!("{name}[{i}]: centroid {:?} vs {want}", s.centroid_px));
            }
            let vertical = ppts.iter().all(|p| p[0] == ppts[0][0]);
            match (&s.segment, pc["line"].is_null()) {
                (None, true) => {}
                (Some(seg), false) if vertical => {
                    n_vertical += 1;
                    let ys = ppts.iter().map(|p| p[1]);
                    let (y0, y1) = (ys.clone().min().unwrap() as f64, ys.max().unwrap() as f64);
                    let x = ppts[0][0] as f64;
                    if (seg.x1, seg.y1, seg.x2, seg.y2) != (x, y0, x, y1) {
                        failures.push(format!("{name}[{i}]: vertical segment {seg:?}"));
                    }
                }
                (Some(seg), false) => {
                    n_segments += 1;
                    let l = &pc["line"];
                    let e = [seg.x1 - f(&l[0]), seg.y1 - f(&l[1]), seg.x2 - f(&l[2]), seg.y2 - f(&l[3])];
                    if e.iter().any(|v| v.abs() > 1.0) {
                        failures.push(format!("{name}[{i}]: segment {seg:?} vs {l}"));
                    }
                }
                (a, _) => failures.push(format!("{name}[{i}]: segment {a:?} vs line {}", pc["line"])),
            }
        }
        assert_eq!(centroids_ref, peer["centroids"].as_array().unwrap().len());
    }
    eprintln!(
        "{} masks, {n_contours} edge contours: {exact_points} with identical point lists; \
         {n_zero_area} of zero area (point-mean centroid); {n_segments} segments compared, \
         {n_vertical} vertical contours (fallback checked); {n_mask_contours} contours of the \
         masks themselves compared; speck filter: {n_speck_px} pixels cleared by OpenCV",
        masks.len()
    );
    assert!(n_speck_px > 0, "the masks must have specks under {SPECK_MIN_PX} px for the filter's comparison");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{} mismatches:\n{}", failures.len(), failures.join("\n"));
}

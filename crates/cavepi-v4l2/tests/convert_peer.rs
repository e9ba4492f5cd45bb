//! Conversion peer: YUYV -> RGB against OpenCV's `cv2.cvtColor(img, cv2.COLOR_YUV2RGB_YUYV)`
//! (opencv-python-headless in the workspace's `.venv`), on random frames of several sizes,
//! including every (Y, U, V) extreme. Bit-exact: the largest difference must be 0.

use std::process::Command;

/// xorshift64*, so the frames are the same on every run.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u8 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 56) as u8
    }
}

const PEER: &str = r#"
import sys, numpy as np, cv2
for spec in sys.argv[1:]:
    path, w, h = spec.split(",")
    w, h = int(w), int(h)
    yuyv = np.fromfile(path, dtype=np.uint8).reshape(h, w, 2)
    rgb = cv2.cvtColor(yuyv, cv2.COLOR_YUV2RGB_YUYV)
    assert rgb.shape == (h, w, 3), rgb.shape
    np.ascontiguousarray(rgb).tofile(path + ".rgb")
print(cv2.__version__)
"#;

#[test]
#[ignore = "peer: OpenCV (Python); the test script runs it with --release -- --include-ignored"]
fn yuyv_to_rgb_matches_opencv_bit_for_bit() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cv2, numpy", "numpy opencv-python-headless");
    let dir = cavepi_testkit::temp_dir("v4l2-yuyv-peer");
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    // 640x480 as the cameras send it, odd heights and pair counts (OpenCV's SIMD and scalar
    // tails), and a frame that walks every Y for every (U, V) corner and centre
    let mut frames: Vec<(usize, usize, Vec<u8>)> = [(640usize, 480usize), (2, 1), (34, 7), (130, 3)]
        .into_iter()
        .map(|(w, h)| (w, h, (0..w * h * 2).map(|_| rng.next()).collect()))
        .collect();
    let mut sweep = Vec::new();
    for (u, v) in [(0u8, 0u8), (0, 255), (255, 0), (255, 255), (128, 128), (16, 240), (240, 16)] {
        for y in 0..=255u8 {
            sweep.extend_from_slice(&[y, u, y.wrapping_add(1), v]);
        }
    }
    frames.push((512, 7, sweep));
    let mut args = Vec::new();
    for (i, (w, h, yuyv)) in frames.iter().enumerate() {
        let p = dir.join(format!("f{i}.yuyv"));
        std::fs::write(&p, yuyv).unwrap();
        args.push(format!("{},{w},{h}", p.display()));
    }
    let out = Command::new(&python).arg("-c").arg(PEER).args(&args).output().expect("run the OpenCV peer");
    assert!(out.status.success(), "the OpenCV peer failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let cv_version = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let mut total = 0usize;
    for (i, (w, h, yuyv)) in frames.iter().enumerate() {
        let want = std::fs::read(dir.join(format!("f{i}.yuyv.rgb"))).unwrap();
        let mut got = vec![0u8; w * h * 3];
        cavepi_v4l2::convert::yuyv_to_rgb(yuyv, *w, *h, 2 * w, &mut got).unwrap();
        assert_eq!(want.len(), got.len(), "frame {i} {w}x{h}");
        let (mut max, mut first) = (0u8, None);
        for (k, (a, b)) in got.iter().zip(&want).enumerate() {
            let d = a.abs_diff(*b);
            if d > max {
                max = d;
                first.get_or_insert(k);
            }
        }
        if let Some(k) = first {
            let px = k / 3;
            let q = (px / 2) * 4;
            panic!(
                "frame {i} {w}x{h}: max difference {max} vs OpenCV {cv_version}; first at pixel {px} channel {}: ours {} cv {} (YUYV {:?})",
                k % 3,
                got[k],
                want[k],
                &yuyv[q..q + 4]
            );
        }
        total += w * h;
    }
    eprintln!("YUYV -> RGB bit-exact with OpenCV {cv_version} on {total} px");
    let _ = std::fs::remove_dir_all(&dir);
}

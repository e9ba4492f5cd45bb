//! Our `cv2.resize(INTER_LINEAR)` reproduction ([`cavepi_onnx::image::resize_u8_linear`])
//! against OpenCV itself (`tests/peers/cv2_resize.py`) on the deployed sizes (a 640x480
//! BGR frame to the 256x256 network input, the 256x256 mask back to 640x480), on exact
//! 2:1 downscales (OpenCV switches to INTER_AREA there) and on odd sizes.

use cavepi_core::rng::Rng;
use cavepi_onnx::image::resize_u8_linear;

#[test]
#[ignore = "peer: onnxruntime (Python); the test script runs it with --release -- --include-ignored"]
fn resize_matches_opencv() {
    let python = cavepi_testkit::peer_python(env!("CARGO_MANIFEST_DIR"), "cv2, numpy", "numpy opencv-python-headless");
    let dir = cavepi_testkit::temp_dir("cv2-resize");
    // (w, h, c, dw, dh, exact): `exact` = bit-identical required, else within 1 level (the
    // module docs name where a scalar tail could differ; no case here has shown it)
    let cases: &[(usize, usize, usize, usize, usize, bool)] = &[
        (640, 480, 3, 256, 256, true),
        (256, 256, 1, 640, 480, true),
        (1280, 720, 3, 256, 256, true),
        (512, 512, 3, 256, 256, true),
        (640, 480, 1, 320, 240, true),
        (333, 251, 3, 97, 203, true),
        (97, 61, 1, 640, 480, true),
        // masks with all-zero rows (the fast path for rows of zeros), grey and colour
        (256, 256, 1, 640, 480, true),
        (320, 240, 3, 256, 256, true),
    ];
    let mut rng = Rng::new(11, 0);
    let mut inputs = Vec::new();
    for (k, &(w, h, c, dw, dh, _)) in cases.iter().enumerate() {
        // smooth structure plus noise, and a hard-edged 0/255 mask for the 1-channel cases
        let data: Vec<u8> = (0..w * h * c)
            .map(|i| {
                let (x, y) = ((i / c) % w, (i / c) / w);
                if k >= 7 {
                    // a band of rows with a blob, zeros elsewhere
                    if (y * 7 / h == 3) && (x * 5 / w == 2) {
                        255
                    } else {
                        0
                    }
                } else if c == 1 && k % 2 == 1 {
                    if ((x as f64 - 0.5 * w as f64).abs() < 0.1 * w as f64) ^ (y % 37 < 5) {
                        255
                    } else {
                        0
                    }
                } else {
                    ((x * 3 + y * 5 + (i % c) * 40) % 200) as u8 + (rng.next_u64() % 56) as u8
                }
            })
            .collect();
        std::fs::write(dir.join(format!("case{k}.raw")), &data).unwrap();
        std::fs::write(
            dir.join(format!("case{k}.json")),
            format!("{{\"w\": {w}, \"h\": {h}, \"c\": {c}, \"dw\": {dw}, \"dh\": {dh}}}"),
        )
        .unwrap();
        inputs.push(data);
    }
    let script = cavepi_testkit::workspace_root(env!("CARGO_MANIFEST_DIR")).join("tests/peers/cv2_resize.py");
    let out = std::process::Command::new(&python).arg(&script).arg(&dir).output().expect("run the cv2 peer");
    assert!(out.status.success(), "peer failed: {}", String::from_utf8_lossy(&out.stderr));
    for (k, &(w, h, c, dw, dh, exact)) in cases.iter().enumerate() {
        let theirs = std::fs::read(dir.join(format!("case{k}.out.raw"))).unwrap();
        let ours = resize_u8_linear(&inputs[k], w, h, c, dw, dh);
        assert_eq!(ours.len(), theirs.len(), "case {k}: size");
        let diff: Vec<i32> = ours.iter().zip(&theirs).map(|(a, b)| (*a as i32 - *b as i32).abs()).collect();
        let (max, n) = (diff.iter().copied().max().unwrap_or(0), diff.iter().filter(|&&d| d > 0).count());
        eprintln!("case {k}: {w}x{h}x{c} -> {dw}x{dh}: {n} of {} values differ, max {max}", diff.len());
        if exact {
            assert_eq!(n, 0, "case {k} ({w}x{h}x{c} -> {dw}x{dh}): {n} values differ from cv2, max {max}");
        } else {
            assert!(max <= 1, "case {k}: differs from cv2 by up to {max}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

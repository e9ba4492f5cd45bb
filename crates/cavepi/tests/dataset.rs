//! `cavepi dataset` end to end: the files, meta.jsonl, the masks against the images'
//! pairing that `eval-seg` reads, and byte-identical output for a seed whatever the
//! number of threads.

use std::path::Path;
use std::process::Command;

fn dataset(out: &Path, split: &str, threads: &str) {
    let o = Command::new(env!("CARGO_BIN_EXE_cavepi"))
        .args(["dataset", "--out", out.to_str().unwrap(), "--count", "12", "--seed", "7", "--size", "96x72"])
        .args(["--split", split, "--quiet"])
        .env("RAYON_NUM_THREADS", threads)
        .output()
        .expect("run cavepi");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The 12 `challenge` images of seed 7 with one more option, into `out`; their meta lines.
fn challenge_with(out: &Path, option: [&str; 2]) -> Vec<serde_json::Value> {
    let o = Command::new(env!("CARGO_BIN_EXE_cavepi"))
        .args(["dataset", "--out", out.to_str().unwrap(), "--count", "12", "--seed", "7", "--size", "96x72"])
        .args(["--split", "challenge", "--quiet"])
        .args(option)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read_to_string(out.join("meta.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (p.file_name().unwrap().to_string_lossy().to_string(), std::fs::read(&p).unwrap())
        })
        .collect();
    v.sort();
    v
}

#[test]
fn two_splits_files_meta_and_determinism() {
    let root = cavepi_testkit::temp_dir("dataset");
    for split in ["train", "challenge"] {
        let (a, b) = (root.join(format!("{split}-1")), root.join(format!("{split}-2")));
        dataset(&a, split, "1");
        dataset(&b, split, "2");
        let (imgs, masks) = (files(&a.join("images")), files(&a.join("masks")));
        assert_eq!(imgs.len(), 12);
        assert_eq!(masks.len(), 12);
        for (k, ((ni, _), (nm, _))) in imgs.iter().zip(&masks).enumerate() {
            assert_eq!(ni, &format!("{k:06}.png"));
            assert_eq!(nm, ni);
        }
        // byte-identical with one thread and with two
        assert_eq!(imgs, files(&b.join("images")), "{split}: images differ between 1 and 2 threads");
        assert_eq!(masks, files(&b.join("masks")));
        let classes = files(&a.join("classes"));
        assert_eq!(classes.len(), 12);
        assert_eq!(classes, files(&b.join("classes")));
        let meta = std::fs::read_to_string(a.join("meta.jsonl")).unwrap();
        assert_eq!(meta, std::fs::read_to_string(b.join("meta.jsonl")).unwrap());
        let lines: Vec<serde_json::Value> = meta.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 12);
        for (k, m) in lines.iter().enumerate() {
            assert_eq!(m["id"], format!("{k:06}"));
            assert_eq!(m["split"], split);
            for key in ["world", "pose", "altitude_m", "light_level", "turbidity_per_m", "water", "gain", "optics"] {
                assert!(!m[key].is_null(), "{split} line {k}: no `{key}`");
            }
            // the mask's rope pixels are what meta says, and 0 / 255 only
            let mask = cavepi_eval::images::load_gray(&a.join("masks").join(format!("{k:06}.png"))).unwrap();
            assert!(mask.data.iter().all(|&x| x == 0 || x == 255));
            let n = mask.data.iter().filter(|&&x| x == 255).count() as u64;
            assert_eq!(m["rope_px"].as_u64(), Some(n));
            if m["away"] == true {
                assert_eq!(n, 0);
            }
            // the class mask: caveline (1) exactly where the mask is 255, ids in the table,
            // and meta's visible classes are the ids present
            let cls = cavepi_eval::images::load_gray(&a.join("classes").join(format!("{k:06}.png"))).unwrap();
            assert_eq!(cls.data.len(), mask.data.len());
            assert!(cls.data.iter().zip(&mask.data).all(|(&c, &m)| (c == 1) == (m == 255)));
            assert!(cls.data.iter().all(|&c| c <= 10));
            let names = [
                "background",
                "caveline",
                "arrow",
                "cookie",
                "root",
                "moss",
                "other_rope",
                "crack",
                "tank_edge",
                "wall",
                "ceiling",
            ];
            let present: Vec<&str> = (1..=10u8).filter(|c| cls.data.contains(c)).map(|c| names[c as usize]).collect();
            let listed: Vec<&str> =
                m["visible_classes"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
            assert_eq!(listed, present, "{split} line {k}");
            // decoys only with --decoys
            assert!(m.as_object().unwrap().contains_key("decoy_rgb"));
            assert!(m["decoy_rgb"].is_null(), "{split} line {k}: decoys without --decoys");
            assert!(m.get("line_rgb").is_none(), "{split} line {k}: a line colour without --line-colours");
        }
        if split == "challenge" {
            assert!(lines.iter().all(|m| m["water"] == "silty-cave" || m["water"] == "coastal"));
            // distractor-rich worlds are favoured: most challenge images see markers or distractors
            let busy = lines.iter().filter(|m| m["distractors"] == true).count();
            assert!(busy >= 6, "only {busy} of 12 challenge images see distractors");
        }
    }
    // with decoys: only where a world has roots, moss or a tank edge to paint, and every
    // image without them is the file it is without --decoys (their draws have a seed stream
    // of their own)
    let z = root.join("challenge-decoys");
    let with = challenge_with(&z, ["--decoys", "0.6"]);
    let (a, b) = (files(&root.join("challenge-1").join("images")), files(&z.join("images")));
    let mut painted = 0;
    for (k, m) in with.iter().enumerate() {
        if m["decoy_rgb"].is_null() {
            assert_eq!(a[k], b[k], "image {k} has no decoys but changed");
        } else {
            let w = m["world"].as_str().unwrap();
            assert!(["tank-rectangle", "tank-slopes", "spring-current", "cave-grotto"].contains(&w), "{w}");
            painted += 1;
        }
    }
    assert!((2..12).contains(&painted), "{painted} of 12 with decoys");
    // with the line recoloured: the same masks everywhere, and the images without a new
    // colour are the files they are without --line-colours (a seed stream of their own)
    let l = root.join("challenge-lines");
    let lined = challenge_with(&l, ["--line-colours", "0.5"]);
    let b = files(&l.join("images"));
    assert_eq!(files(&root.join("challenge-1").join("masks")), files(&l.join("masks")));
    let mut recoloured = 0;
    for (k, m) in lined.iter().enumerate() {
        match m.get("line_rgb") {
            None => assert_eq!(a[k], b[k], "image {k} keeps its line's colour but changed"),
            Some(rgb) => {
                assert_eq!(rgb.as_array().map(|v| v.len()), Some(3), "image {k}: {rgb}");
                if m["rope_px"].as_u64() > Some(0) {
                    assert_ne!(a[k], b[k], "image {k}: the line was recoloured but the image is the same");
                }
                recoloured += 1;
            }
        }
    }
    assert!((2..11).contains(&recoloured), "{recoloured} of 12 recoloured");
    // another seed, other images
    let c = root.join("train-seed8");
    let o = Command::new(env!("CARGO_BIN_EXE_cavepi"))
        .args(["dataset", "--out", c.to_str().unwrap(), "--count", "3", "--seed", "8", "--size", "96x72", "--quiet"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_ne!(files(&c.join("images"))[0], files(&root.join("train-1").join("images"))[0]);
    // bad arguments are errors, not panics
    for bad in [
        ["--split", "test"],
        ["--size", "96"],
        ["--worlds", "nowhere"],
        ["--decoys", "1.5"],
        ["--line-colours", "-0.1"],
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_cavepi"))
            .args(["dataset", "--out", root.join("bad").to_str().unwrap(), "--count", "2", "--quiet"])
            .args(bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("error") && !err.contains("panicked"), "{bad:?}: {err}");
    }
}

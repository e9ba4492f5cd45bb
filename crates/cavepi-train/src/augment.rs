//! Training-time augmentation, deterministic for a seed.
//!
//! Each sample's draws come from a generator seeded by `(seed, epoch, index)` only, so a batch
//! is the same whatever the thread count or the order samples are processed in, and a resumed
//! run sees the same augmented images as an uninterrupted one.
//!
//! In order, each with its probability: horizontal flip (0.5), vertical flip (0.5), rotation by
//! a uniform angle in [-180, 180) deg about the centre (0.5; bilinear for the image, nearest for
//! the mask, edge pixels replicated outside), gamma in [0.7, 1.5] (0.5), contrast in [0.6, 1.4]
//! about mid-grey and brightness in [-0.15, 0.15] (0.8), a colour cast of per-channel gains in
//! [0.75, 1.25] (0.5), a 3x3 binomial blur (0.25), Gaussian noise of sd in [0.01, 0.06] (0.3).
//! The down camera sees the rope at any heading, so rotations and flips change nothing the
//! network should care about; the photometric terms stand in for the water, light and camera
//! changes of the twin's optics and of real caves.
//!
//! Random crops ([`augment_crop`]): the window's top-left corner is drawn first, uniform over
//! the positions that keep it inside the frame, from the same generator. The geometric warp is
//! evaluated only at the window's pixels (so the crop is exactly a window of the full-size
//! flipped and rotated image, with its real content in the corners), then the photometric terms
//! run on the window alone: a crop of a quarter of the pixels costs about a quarter of the time.

use cavepi_core::rng::Rng;

/// What augmentation does, and with which strengths.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Augment {
    /// Geometric transforms (flips, rotation).
    pub geometric: bool,
    /// Photometric transforms (gamma, contrast, brightness, cast, blur, noise).
    pub photometric: bool,
}

impl Default for Augment {
    fn default() -> Self {
        Self { geometric: true, photometric: true }
    }
}

/// The generator of sample `index` in `epoch`.
pub fn sample_rng(seed: u64, epoch: usize, index: usize) -> Rng {
    Rng::new(seed, 0xa0_0000_0000 ^ ((epoch as u64) << 24) ^ index as u64)
}

/// Augment one sample: `rgb` (H x W x 3, 8-bit) and `mask` (H x W, 0/1) to an RGB float image
/// in [0, 1] (H x W x 3) and the transformed mask.
pub fn augment(aug: &Augment, rgb: &[u8], mask: &[u8], hw: [usize; 2], rng: &mut Rng) -> (Vec<f32>, Vec<u8>) {
    augment_crop(aug, rgb, mask, hw, None, rng)
}

/// The top-left corner `[y, x]` of a `crop` window in a frame of `hw`, uniform over the
/// positions inside the frame (`crop` no larger than `hw`).
pub fn crop_origin(hw: [usize; 2], crop: [usize; 2], rng: &mut Rng) -> [usize; 2] {
    [0, 1].map(|i| {
        let n = (hw[i].saturating_sub(crop[i]) + 1) as u64;
        (rng.next_u64() % n) as usize
    })
}

/// [`augment`], then a random `crop` window (`[H, W]`, no larger than `hw`) of the result:
/// image (crop H x W x 3, in [0, 1]) and mask (crop H x W). The window's corner is drawn first
/// ([`crop_origin`]); without `crop` this is [`augment`] exactly. The warp is computed at the
/// window's pixels only and the photometric terms on the window (see the module documentation).
pub fn augment_crop(
    aug: &Augment,
    rgb: &[u8],
    mask: &[u8],
    hw: [usize; 2],
    crop: Option<[usize; 2]>,
    rng: &mut Rng,
) -> (Vec<f32>, Vec<u8>) {
    let (out_hw, origin) = match crop {
        Some(c) => (c, crop_origin(hw, c, rng)),
        None => (hw, [0, 0]),
    };
    let [h, w] = out_hw;
    let (mut img, mut m) = if crop.is_some() && !aug.geometric {
        window(rgb, mask, hw, out_hw, origin)
    } else {
        (rgb.iter().map(|&p| p as f32 / 255.0).collect(), mask.to_vec())
    };
    if aug.geometric {
        let (fh, fv) = (rng.uniform() < 0.5, rng.uniform() < 0.5);
        let rot = if rng.uniform() < 0.5 { Some((rng.uniform() * 2.0 - 1.0) * std::f64::consts::PI) } else { None };
        (img, m) = warp_window(&img, &m, hw, out_hw, origin, fh, fv, rot);
    }
    let hw = out_hw;
    if aug.photometric {
        let gamma = (rng.uniform() < 0.5).then(|| 0.7 + 0.8 * rng.uniform());
        let cb = (rng.uniform() < 0.8).then(|| (0.6 + 0.8 * rng.uniform(), 0.3 * rng.uniform() - 0.15));
        let cast = (rng.uniform() < 0.5).then(|| [0; 3].map(|_| 0.75 + 0.5 * rng.uniform()));
        for px in img.chunks_exact_mut(3) {
            for (c, v) in px.iter_mut().enumerate() {
                let mut x = *v as f64;
                if let Some(g) = gamma {
                    x = x.powf(g);
                }
                if let Some((k, b)) = cb {
                    x = (x - 0.5) * k + 0.5 + b;
                }
                if let Some(g) = cast {
                    x *= g[c];
                }
                *v = x.clamp(0.0, 1.0) as f32;
            }
        }
        if rng.uniform() < 0.25 {
            img = blur3(&img, hw);
        }
        if rng.uniform() < 0.3 {
            let sd = 0.01 + 0.05 * rng.uniform();
            for v in img.iter_mut() {
                *v = (*v as f64 + rng.gauss(sd)).clamp(0.0, 1.0) as f32;
            }
        }
    }
    debug_assert_eq!(img.len(), h * w * 3);
    (img, m)
}

/// The `out_hw` window at `origin` (`[y, x]`) of an 8-bit image and its mask, the image as
/// floats in [0, 1].
fn window(rgb: &[u8], mask: &[u8], hw: [usize; 2], out_hw: [usize; 2], origin: [usize; 2]) -> (Vec<f32>, Vec<u8>) {
    let ([oh, ow], [y0, x0], w) = (out_hw, origin, hw[1]);
    let mut img = Vec::with_capacity(oh * ow * 3);
    let mut m = Vec::with_capacity(oh * ow);
    for y in y0..y0 + oh {
        img.extend(rgb[(y * w + x0) * 3..(y * w + x0 + ow) * 3].iter().map(|&p| p as f32 / 255.0));
        m.extend_from_slice(&mask[y * w + x0..y * w + x0 + ow]);
    }
    (img, m)
}

/// Flips and rotation as one inverse mapping of output to source pixels.
#[cfg(test)]
fn warp(img: &[f32], mask: &[u8], hw: [usize; 2], fh: bool, fv: bool, rot: Option<f64>) -> (Vec<f32>, Vec<u8>) {
    warp_window(img, mask, hw, hw, [0, 0], fh, fv, rot)
}

/// Flips and rotation of the full frame `hw`, evaluated at the `out_hw` window whose top-left
/// corner is `origin` (`[y, x]`) in the warped frame: one inverse mapping of output to source
/// pixels, the rotation about the full frame's centre.
#[allow(clippy::too_many_arguments)]
fn warp_window(
    img: &[f32],
    mask: &[u8],
    hw: [usize; 2],
    out_hw: [usize; 2],
    origin: [usize; 2],
    fh: bool,
    fv: bool,
    rot: Option<f64>,
) -> (Vec<f32>, Vec<u8>) {
    let [h, w] = hw;
    let [oh, ow] = out_hw;
    let (cy, cx) = ((h as f64 - 1.0) / 2.0, (w as f64 - 1.0) / 2.0);
    let (s, c) = rot.unwrap_or(0.0).sin_cos();
    let mut out = vec![0f32; oh * ow * 3];
    let mut mout = vec![0u8; oh * ow];
    let clampi = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    for oy in 0..oh {
        for ox in 0..ow {
            let (y, x) = (oy + origin[0], ox + origin[1]);
            // rotate the output coordinate back, then flip
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            let (mut sx, mut sy) = (c * dx + s * dy + cx, -s * dx + c * dy + cy);
            if fh {
                sx = w as f64 - 1.0 - sx;
            }
            if fv {
                sy = h as f64 - 1.0 - sy;
            }
            let o = oy * ow + ox;
            mout[o] = mask[clampi(sy.round() as i64, h) * w + clampi(sx.round() as i64, w)];
            let (x0, y0) = (sx.floor(), sy.floor());
            let (ax, ay) = ((sx - x0) as f32, (sy - y0) as f32);
            let (x0, y0) = (x0 as i64, y0 as i64);
            let (xa, xb, ya, yb) = (clampi(x0, w), clampi(x0 + 1, w), clampi(y0, h), clampi(y0 + 1, h));
            for ch in 0..3 {
                let p = |yy: usize, xx: usize| img[(yy * w + xx) * 3 + ch];
                let top = p(ya, xa) * (1.0 - ax) + p(ya, xb) * ax;
                let bot = p(yb, xa) * (1.0 - ax) + p(yb, xb) * ax;
                out[o * 3 + ch] = top * (1.0 - ay) + bot * ay;
            }
        }
    }
    (out, mout)
}

/// 3x3 binomial blur ([1 2 1] / 4 each way), edges replicated.
fn blur3(img: &[f32], hw: [usize; 2]) -> Vec<f32> {
    let [h, w] = hw;
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut dst = vec![0f32; src.len()];
        for y in 0..h {
            for x in 0..w {
                for ch in 0..3 {
                    let at = |yy: usize, xx: usize| src[(yy * w + xx) * 3 + ch];
                    let v = if horizontal {
                        at(y, x.saturating_sub(1)) + 2.0 * at(y, x) + at(y, (x + 1).min(w - 1))
                    } else {
                        at(y.saturating_sub(1), x) + 2.0 * at(y, x) + at((y + 1).min(h - 1), x)
                    };
                    dst[(y * w + x) * 3 + ch] = v / 4.0;
                }
            }
        }
        dst
    };
    pass(&pass(img, true), false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pattern(hw: [usize; 2]) -> (Vec<u8>, Vec<u8>) {
        let [h, w] = hw;
        let rgb = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
        // a vertical "rope" in column 2
        let mask = (0..h * w).map(|i| u8::from(i % w == 2)).collect();
        (rgb, mask)
    }

    #[test]
    fn same_seed_same_result_other_seed_other_result() {
        let hw = [16, 24];
        let (rgb, mask) = pattern(hw);
        let a = augment(&Augment::default(), &rgb, &mask, hw, &mut sample_rng(1, 3, 7));
        let b = augment(&Augment::default(), &rgb, &mask, hw, &mut sample_rng(1, 3, 7));
        assert_eq!(a, b);
        let differ = (0..20).any(|i| augment(&Augment::default(), &rgb, &mask, hw, &mut sample_rng(2, 3, i)) != a);
        assert!(differ);
    }

    #[test]
    fn flips_move_image_and_mask_together() {
        let hw = [4, 6];
        let (rgb, mask) = pattern(hw);
        let img: Vec<f32> = rgb.iter().map(|&p| p as f32 / 255.0).collect();
        let (out, m) = warp(&img, &mask, hw, true, false, None);
        // column 2 goes to column 6 - 1 - 2 = 3, pixels exactly copied
        for y in 0..4 {
            assert_eq!(m[y * 6 + 3], 1);
            assert_eq!(m[y * 6 + 2], 0);
            for ch in 0..3 {
                assert_eq!(out[(y * 6 + 3) * 3 + ch], img[(y * 6 + 2) * 3 + ch]);
            }
        }
        // a half turn equals both flips
        let (r, rm) = warp(&img, &mask, hw, false, false, Some(std::f64::consts::PI));
        let (f, fm) = warp(&img, &mask, hw, true, true, None);
        assert_eq!(rm, fm);
        assert!(r.iter().zip(&f).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn photometric_keeps_the_mask_and_range() {
        let hw = [8, 8];
        let (rgb, mask) = pattern(hw);
        let aug = Augment { geometric: false, photometric: true };
        for i in 0..10 {
            let (img, m) = augment(&aug, &rgb, &mask, hw, &mut sample_rng(5, 0, i));
            assert_eq!(m, mask);
            assert!(img.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn crops_are_windows_of_the_full_size_augmentation() {
        let hw = [16, 24];
        let (rgb, mask) = pattern(hw);
        let crop = [8, 16];
        // without augmentation: a plain window at the drawn corner
        let none = Augment { geometric: false, photometric: false };
        for i in 0..10 {
            let [y0, x0] = crop_origin(hw, crop, &mut sample_rng(4, 1, i));
            assert!(y0 <= 8 && x0 <= 8);
            let (img, m) = augment_crop(&none, &rgb, &mask, hw, Some(crop), &mut sample_rng(4, 1, i));
            assert_eq!((img.len(), m.len()), (8 * 16 * 3, 8 * 16));
            for y in 0..8 {
                for x in 0..16 {
                    assert_eq!(m[y * 16 + x], mask[(y + y0) * 24 + x + x0]);
                    assert_eq!(img[(y * 16 + x) * 3], rgb[((y + y0) * 24 + x + x0) * 3] as f32 / 255.0);
                }
            }
        }
        // geometric: the window of the full-size warp with the same draws, bit for bit
        let geo = Augment { geometric: true, photometric: false };
        let mut corners = std::collections::BTreeSet::new();
        for i in 0..10 {
            let mut g = sample_rng(4, 2, i);
            let [y0, x0] = crop_origin(hw, crop, &mut g);
            corners.insert((y0, x0));
            let (full, fm) = augment(&geo, &rgb, &mask, hw, &mut g);
            let (img, m) = augment_crop(&geo, &rgb, &mask, hw, Some(crop), &mut sample_rng(4, 2, i));
            for y in 0..8 {
                for x in 0..16 {
                    assert_eq!(m[y * 16 + x], fm[(y + y0) * 24 + x + x0]);
                    for ch in 0..3 {
                        assert_eq!(img[(y * 16 + x) * 3 + ch], full[((y + y0) * 24 + x + x0) * 3 + ch]);
                    }
                }
            }
        }
        assert!(corners.len() > 3, "the corner is not random: {corners:?}");
        // a crop of the whole frame is the full augmentation after one draw
        let all = augment_crop(&Augment::default(), &rgb, &mask, hw, Some(hw), &mut sample_rng(1, 0, 0));
        assert_eq!(all.0.len(), 16 * 24 * 3);
        assert!(all.0.iter().all(|v| (0.0..=1.0).contains(v)));
        // deterministic
        let again = augment_crop(&Augment::default(), &rgb, &mask, hw, Some(crop), &mut sample_rng(1, 0, 3));
        assert_eq!(again, augment_crop(&Augment::default(), &rgb, &mask, hw, Some(crop), &mut sample_rng(1, 0, 3)));
    }
}

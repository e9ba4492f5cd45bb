//! Pixel-level stages of the deployed chain, reproduced from OpenCV's arithmetic:
//! `cv2.resize(..., INTER_LINEAR)` on 8-bit images, the `(2/255) x - 1` (or ImageNet)
//! normalisation into CHW float32, and the two-class argmax as `numpy.argmax` does it.
//!
//! Scope and limitations:
//! - [`resize_u8_linear`] follows OpenCV's generic INTER_LINEAR path for `CV_8U`: half-pixel
//!   centres `src = (dst + 0.5) * scale - 0.5`, 11-bit fixed-point weights rounded from float,
//!   edge clamping as `resizeGeneric_`, and the vertical pass as its SIMD kernel
//!   (`VResizeLinearVec_32s8u`: `((S0 >> 4) * b0 >> 16) + ((S1 >> 4) * b1 >> 16) + 2 >> 2`).
//!   OpenCV uses scalar rounding (`(S0 b0 + S1 b1 + 2^21) >> 22`) for the last bytes of a row
//!   whose length (width x channels) is not a multiple of its vector width; there a value may
//!   differ by 1. The deployed sizes (256 x 3 and 640 bytes per row) are multiples of 64.
//!   An exact 2:1 downscale on both axes switches to INTER_AREA, as OpenCV does.
//!   `tests/resize_peer.rs` checks bit-exactness against opencv-python-headless 5.1 on the
//!   deployed sizes, exact 2:1 downscales and odd sizes (all identical so far).
//! - Channel swap, normalisation and argmax are exact (float32 arithmetic in numpy's order).

/// Fixed-point scale of OpenCV's INTER_LINEAR coefficients (`INTER_RESIZE_COEF_BITS` = 11).
const COEF_SCALE: f32 = 2048.0;

/// One axis of the interpolation: for every destination index the two source indices and
/// their fixed-point weights.
struct Taps {
    i0: Vec<usize>,
    i1: Vec<usize>,
    w0: Vec<i32>,
    w1: Vec<i32>,
}

/// OpenCV's `saturate_cast<short>(float)`: round half to even, then clamp.
fn coef(v: f32) -> i32 {
    (v * COEF_SCALE).round_ties_even().clamp(i16::MIN as f32, i16::MAX as f32) as i32
}

/// `horizontal`: OpenCV clamps both the index and the fraction at the edges on the x axis;
/// on the y axis it keeps the fraction and clamps the row indices only.
fn taps(src: usize, dst: usize, horizontal: bool) -> Taps {
    let scale = 1.0 / (dst as f64 / src as f64);
    let last = src as i64 - 1;
    let mut t = Taps { i0: Vec::with_capacity(dst), i1: Vec::with_capacity(dst), w0: vec![], w1: vec![] };
    for d in 0..dst {
        let mut f = ((d as f64 + 0.5) * scale - 0.5) as f32;
        let mut s = f.floor() as i64;
        f -= s as f32;
        if horizontal {
            if s < 0 {
                s = 0;
                f = 0.0;
            }
            if s >= last {
                s = last;
                f = 0.0;
            }
        }
        t.i0.push(s.clamp(0, last) as usize);
        t.i1.push((s + 1).clamp(0, last) as usize);
        t.w0.push(coef(1.0 - f));
        t.w1.push(coef(f));
    }
    t
}

/// The vertical combination of two horizontally interpolated rows, as OpenCV's SIMD kernel.
#[inline]
fn vmix(s0: i32, s1: i32, b0: i32, b1: i32) -> u8 {
    let p0 = ((s0 >> 4).clamp(i16::MIN as i32, i16::MAX as i32) * b0) >> 16;
    let p1 = ((s1 >> 4).clamp(i16::MIN as i32, i16::MAX as i32) * b1) >> 16;
    let sum = (p0 + p1).clamp(i16::MIN as i32, i16::MAX as i32);
    ((sum + 2) >> 2).clamp(0, 255) as u8
}

/// Resize an interleaved 8-bit image of `cn` channels like `cv2.resize(src, (dw, dh))`
/// (INTER_LINEAR). `src.len()` must be `sw * sh * cn`; sizes must be non-zero (the caller
/// checks both). Returns `dw * dh * cn` bytes.
pub fn resize_u8_linear(src: &[u8], sw: usize, sh: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    debug_assert_eq!(src.len(), sw * sh * cn);
    if sw == dw && sh == dh {
        return src.to_vec();
    }
    if sw == 2 * dw && sh == 2 * dh {
        return area_half(src, sw, cn, dw, dh);
    }
    let tx = taps(sw, dw, true);
    let ty = taps(sh, dh, false);
    let row_len = dw * cn;
    // Per destination sample: the two source byte offsets in a row and their weights.
    let mut hx: Vec<(usize, usize, i32, i32)> = Vec::with_capacity(row_len);
    for x in 0..dw {
        for c in 0..cn {
            hx.push((tx.i0[x] * cn + c, tx.i1[x] * cn + c, tx.w0[x], tx.w1[x]));
        }
    }
    // The horizontal pass of one source row; `None` for a row of zeros (all its outputs are 0).
    let hrow = |y: usize, out: &mut Vec<i32>| -> bool {
        let line = &src[y * sw * cn..(y + 1) * sw * cn];
        if line.iter().all(|&v| v == 0) {
            return false;
        }
        out.clear();
        out.extend(hx.iter().map(|&(a, b, w0, w1)| line[a] as i32 * w0 + line[b] as i32 * w1));
        true
    };
    // A two-row ring, as OpenCV's: y0 and y1 never decrease down the image.
    let mut rows: [(usize, bool, Vec<i32>); 2] =
        [(usize::MAX, false, Vec::with_capacity(row_len)), (usize::MAX, false, Vec::with_capacity(row_len))];
    let mut dst = vec![0u8; row_len * dh];
    for (y, out) in dst.chunks_exact_mut(row_len).enumerate() {
        let (y0, y1) = (ty.i0[y], ty.i1[y]);
        for want in [y0, y1] {
            if rows[0].0 != want && rows[1].0 != want {
                // replace the slot holding the row no longer needed (the smaller index)
                let slot = if rows[0].0 == y0 || (rows[1].0 != y0 && rows[0].0 > rows[1].0) { 1 } else { 0 };
                let r = &mut rows[slot];
                r.1 = hrow(want, &mut r.2);
                r.0 = want;
            }
        }
        let get = |want: usize| if rows[0].0 == want { &rows[0] } else { &rows[1] };
        let (r0, r1) = (get(y0), get(y1));
        let (b0, b1) = (ty.w0[y], ty.w1[y]);
        match (r0.1, r1.1) {
            (false, false) => {} // both source rows are zero: so is this one
            (true, true) => {
                out.iter_mut().zip(r0.2.iter().zip(&r1.2)).for_each(|(o, (&s0, &s1))| *o = vmix(s0, s1, b0, b1))
            }
            (true, false) => out.iter_mut().zip(&r0.2).for_each(|(o, &s0)| *o = vmix(s0, 0, b0, b1)),
            (false, true) => out.iter_mut().zip(&r1.2).for_each(|(o, &s1)| *o = vmix(0, s1, b0, b1)),
        }
    }
    dst
}

/// OpenCV's INTER_AREA fast path for an exact 2:1 downscale: rounded mean of 2x2 blocks.
fn area_half(src: &[u8], sw: usize, cn: usize, dw: usize, dh: usize) -> Vec<u8> {
    let mut dst = Vec::with_capacity(dw * dh * cn);
    let stride = sw * cn;
    for y in 0..dh {
        let (r0, r1) = (2 * y * stride, (2 * y + 1) * stride);
        for x in 0..dw {
            for c in 0..cn {
                let i = 2 * x * cn + c;
                let s = src[r0 + i] as u32 + src[r0 + i + cn] as u32 + src[r1 + i] as u32 + src[r1 + i + cn] as u32;
                dst.push(((s + 2) >> 2) as u8);
            }
        }
    }
    dst
}

/// How network input values are made from 8-bit pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Normalisation {
    /// The deployed CavePI model: `(2/255) * x - 1`, in float32 as numpy computes it.
    #[default]
    Paper,
    /// torchvision's ImageNet statistics on `x / 255` (mean 0.485/0.456/0.406, std
    /// 0.229/0.224/0.225 for R/G/B), each applied to the colour that lands in a channel.
    ImageNet,
}

/// Which colour goes into network input channel 0, 1, 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ChannelOrder {
    /// B, G, R: what the authors feed (OpenCV frames). The default.
    #[default]
    Bgr,
    /// R, G, B.
    Rgb,
}

/// Interleaved RGB bytes of a `w x h` image to a CHW float32 buffer in `order`, normalised.
pub fn rgb_to_chw(rgb: &[u8], w: usize, h: usize, order: ChannelOrder, norm: Normalisation) -> Vec<f32> {
    let plane = w * h;
    let mut out = vec![0f32; 3 * plane];
    // Source colour index (0 R, 1 G, 2 B) for each output channel.
    let src_of = match order {
        ChannelOrder::Bgr => [2usize, 1, 0],
        ChannelOrder::Rgb => [0usize, 1, 2],
    };
    const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
    const STD: [f32; 3] = [0.229, 0.224, 0.225];
    let k = (2.0f64 / 255.0) as f32;
    for (c, &s) in src_of.iter().enumerate() {
        let dst = &mut out[c * plane..(c + 1) * plane];
        for (o, px) in dst.iter_mut().zip(rgb.chunks_exact(3)) {
            let v = px[s] as f32;
            *o = match norm {
                Normalisation::Paper => k * v - 1.0,
                Normalisation::ImageNet => (v / 255.0 - MEAN[s]) / STD[s],
            };
        }
    }
    out
}

/// Per-pixel argmax of 2-class NCHW logits (batch 1) scaled to 0/255: class 1 only where its
/// logit is strictly greater (ties go to class 0, as `numpy.argmax`); a NaN counts as the
/// maximum, the first one winning, also as numpy.
pub fn argmax_mask(logits: &[f32], plane: usize) -> Vec<u8> {
    let (l0, l1) = logits.split_at(plane.min(logits.len()));
    l0.iter()
        .zip(l1)
        .map(|(&a, &b)| {
            if a.is_nan() {
                0
            } else if b.is_nan() || b > a {
                255
            } else {
                0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_constant_images() {
        let src: Vec<u8> = (0..12).map(|v| v as u8 * 20).collect();
        assert_eq!(resize_u8_linear(&src, 4, 3, 1, 4, 3), src);
        let flat = vec![77u8; 640 * 480 * 3];
        assert!(resize_u8_linear(&flat, 640, 480, 3, 256, 256).iter().all(|&v| v == 77));
        let flat = vec![255u8; 256 * 256];
        assert!(resize_u8_linear(&flat, 256, 256, 1, 640, 480).iter().all(|&v| v == 255));
    }

    #[test]
    fn half_pixel_centres_and_edges() {
        // 2 -> 4 upscale of [0, 200]: cv2 gives [0, 50, 150, 200].
        assert_eq!(resize_u8_linear(&[0, 200], 2, 1, 1, 4, 1), vec![0, 50, 150, 200]);
        // Vertical too: a column.
        assert_eq!(resize_u8_linear(&[0, 200], 1, 2, 1, 1, 4), vec![0, 50, 150, 200]);
        // 4 -> 2 downscale of [0, 100, 200, 255] is INTER_AREA: [(0+100)/2, (200+255)/2 rounded].
        assert_eq!(resize_u8_linear(&[0, 100, 200, 255, 0, 100, 200, 255], 4, 2, 1, 2, 1), vec![50, 228]);
        // 3 -> 2 on x: src x = 0.25 and 1.75: 0.75*0 + 0.25*90 = 22.5 -> 23 (fixed point), 0.25*90+0.75*180 = 157.5 -> 158.
        assert_eq!(resize_u8_linear(&[0, 90, 180], 3, 1, 1, 2, 1), vec![23, 158]);
    }

    #[test]
    fn normalisation_and_channel_swap() {
        let px = [0u8, 128, 255];
        let bgr = rgb_to_chw(&px, 1, 1, ChannelOrder::Bgr, Normalisation::Paper);
        assert_eq!(bgr, vec![1.0, (2.0f64 / 255.0) as f32 * 128.0 - 1.0, -1.0]);
        let rgb = rgb_to_chw(&px, 1, 1, ChannelOrder::Rgb, Normalisation::ImageNet);
        assert!((rgb[0] + 0.485 / 0.229).abs() < 1e-6);
        assert!((rgb[2] - (1.0 - 0.406) / 0.225).abs() < 1e-6);
    }

    #[test]
    fn argmax_ties_and_nans_follow_numpy() {
        // Pixels: class 0 wins, tie, class 0 wins, both NaN, class 1 wins, class-1 NaN.
        let l = [1.0, 0.0, 2.0, f32::NAN, 0.5, 0.3, 0.0, 0.0, 1.0, f32::NAN, 1.0, f32::NAN];
        assert_eq!(argmax_mask(&l, 6), vec![0, 0, 0, 0, 255, 255]);
    }
}

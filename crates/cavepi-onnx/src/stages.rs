//! The deployed chain split into its stages, so callers can time them separately
//! (`cavepi detect` and `cavepi bench` report per-stage latency):
//! [`preprocess`] (resize to the model size, colour order, normalise) ->
//! [`Segmenter::infer_logits`](crate::Segmenter::infer_logits) -> [`logits_to_mask`]
//! (class decision by comparing the two logits: no softmax and no argmax pass, then 0/255
//! and the bilinear resize back to the frame). [`Segmenter::segment`](crate::Segmenter::segment)
//! is exactly these three in a row.

use cavepi_core::messages::{GrayImage, RgbImage};

use crate::error::{Error, Result};
use crate::image::{argmax_mask, resize_u8_linear, rgb_to_chw};
use crate::segmenter::SegmenterConfig;

/// Check that `frame`'s buffer matches its size and is not empty.
pub fn check_frame(frame: &RgbImage) -> Result<()> {
    let (fw, fh) = (frame.width as usize, frame.height as usize);
    let expected = fw * fh * 3;
    if fw == 0 || fh == 0 || frame.data.len() != expected {
        return Err(Error::Image {
            kind: "RGB",
            width: frame.width,
            height: frame.height,
            expected,
            got: frame.data.len(),
        });
    }
    Ok(())
}

/// A camera frame to the network's `1 x 3 x H x W` input (`hw` = `[H, W]`): bilinear resize
/// as `cv2.resize`, the configured colour order and normalisation.
pub fn preprocess(frame: &RgbImage, hw: [usize; 2], cfg: &SegmenterConfig) -> Result<Vec<f32>> {
    check_frame(frame)?;
    let [h, w] = hw;
    let small = resize_u8_linear(&frame.data, frame.width as usize, frame.height as usize, 3, w, h);
    Ok(rgb_to_chw(&small, w, h, cfg.channel_order, cfg.normalisation))
}

/// `1 x 2 x H x W` logits to a frame-sized mask: 255 where the caveline logit is strictly
/// greater than the background one (ties to background, as `numpy.argmax`), then the
/// bilinear resize to `frame_w x frame_h` (edge pixels take intermediate values, as the
/// authors' `cv2.resize` of the 0/255 mask does).
pub fn logits_to_mask(logits: &[f32], hw: [usize; 2], frame_w: u32, frame_h: u32) -> GrayImage {
    let [h, w] = hw;
    let small = argmax_mask(logits, h * w);
    let data = resize_u8_linear(&small, w, h, 1, frame_w as usize, frame_h as usize);
    GrayImage { width: frame_w, height: frame_h, data }
}

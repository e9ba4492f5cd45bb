//! The detector's picture of a frame, like the authors' processed image: the mask blended on
//! the frame, the fitted line segments, the image centre and an arrow from the centre to the
//! planner's waypoint, with the state and heading error written in a corner.

use crate::plots::{register_font, PlotError};
use cavepi_core::messages::{ContourSummary, GrayImage, Guidance, RgbImage};
use plotters::prelude::*;

/// Colours and weights of the overlay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverlayStyle {
    /// Mask tint, RGB.
    pub mask_rgb: [u8; 3],
    /// Weight of the tint where the mask is 255 (0..1).
    pub mask_alpha: f32,
    /// Fitted segments, RGB.
    pub line_rgb: [u8; 3],
    /// Waypoint arrow and image centre, RGB.
    pub arrow_rgb: [u8; 3],
}

impl Default for OverlayStyle {
    fn default() -> Self {
        Self { mask_rgb: [0, 255, 0], mask_alpha: 0.45, line_rgb: [255, 255, 0], arrow_rgb: [255, 0, 255] }
    }
}

/// Blend `mask` (frame-sized, 0..255 weights) on `frame` in `style.mask_rgb`.
pub fn blend_mask(frame: &RgbImage, mask: &GrayImage, style: &OverlayStyle) -> RgbImage {
    let mut out = frame.clone();
    if (mask.width, mask.height) != (frame.width, frame.height) {
        return out;
    }
    for (px, &m) in out.data.chunks_exact_mut(3).zip(&mask.data) {
        if m == 0 {
            continue;
        }
        let a = style.mask_alpha * f32::from(m) / 255.0;
        for (c, &t) in px.iter_mut().zip(&style.mask_rgb) {
            *c = (f32::from(*c) * (1.0 - a) + f32::from(t) * a).round() as u8;
        }
    }
    out
}

/// The whole overlay: tinted mask, segments of `contours`, centre cross, waypoint arrow
/// and a caption. `label` names the image in errors.
pub fn detection_overlay(
    frame: &RgbImage,
    mask: &GrayImage,
    contours: &[ContourSummary],
    guidance: &Guidance,
    style: &OverlayStyle,
    label: &str,
) -> Result<RgbImage, PlotError> {
    register_font();
    let mut out = blend_mask(frame, mask, style);
    let (w, h) = (frame.width, frame.height);
    let err = |e: String| PlotError { file: label.to_string(), message: e };
    {
        let root = BitMapBackend::with_buffer(&mut out.data, (w, h)).into_drawing_area();
        let rgb = |c: [u8; 3]| RGBColor(c[0], c[1], c[2]);
        let thick = ((w.min(h) as f64 / 240.0).round() as u32).max(1);
        for c in contours {
            if let Some(s) = &c.segment {
                let p = [(s.x1.round() as i32, s.y1.round() as i32), (s.x2.round() as i32, s.y2.round() as i32)];
                root.draw(&PathElement::new(p, rgb(style.line_rgb).stroke_width(thick + 1)))
                    .map_err(|e| err(e.to_string()))?;
            }
        }
        let (cx, cy) = ((w / 2) as i32, (h / 2) as i32);
        let arm = (w.min(h) / 40).max(3) as i32;
        let centre = rgb(style.arrow_rgb).stroke_width(thick);
        root.draw(&PathElement::new([(cx - arm, cy), (cx + arm, cy)], centre)).map_err(|e| err(e.to_string()))?;
        root.draw(&PathElement::new([(cx, cy - arm), (cx, cy + arm)], centre)).map_err(|e| err(e.to_string()))?;
        if let Some([u, v]) = guidance.waypoint_px {
            let (tx, ty) = (u.round() as i32, v.round() as i32);
            root.draw(&PathElement::new([(cx, cy), (tx, ty)], rgb(style.arrow_rgb).stroke_width(thick + 1)))
                .map_err(|e| err(e.to_string()))?;
            // arrow head: two strokes at +/- 25 deg from the shaft, back from the tip
            let (dx, dy) = ((tx - cx) as f64, (ty - cy) as f64);
            let len = dx.hypot(dy);
            if len > 1.0 {
                let head = ((3 * arm) as f64).min(0.4 * len);
                let a = dy.atan2(dx);
                for s in [-1.0, 1.0] {
                    let b = a + std::f64::consts::PI - s * 25f64.to_radians();
                    let q = (tx + (head * b.cos()).round() as i32, ty + (head * b.sin()).round() as i32);
                    root.draw(&PathElement::new([(tx, ty), q], rgb(style.arrow_rgb).stroke_width(thick + 1)))
                        .map_err(|e| err(e.to_string()))?;
                }
            }
            root.draw(&Circle::new((tx, ty), arm / 2 + 1, rgb(style.arrow_rgb).filled()))
                .map_err(|e| err(e.to_string()))?;
        }
        let size = (h as f64 / 20.0).max(10.0);
        let caption = if guidance.line_seen {
            format!("{}  psi {:+.1} deg", guidance.direction.name(), guidance.psi_deg)
        } else {
            "lost".to_string()
        };
        let font = ("sans-serif", size).into_font().color(&WHITE);
        root.draw(&Text::new(caption, (6, 4), font)).map_err(|e| err(e.to_string()))?;
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cavepi_core::messages::{Segment, TrackingSignal};

    #[test]
    fn blend_tints_only_the_mask() {
        let frame = RgbImage { width: 2, height: 1, data: vec![100, 100, 100, 100, 100, 100] };
        let mask = GrayImage { width: 2, height: 1, data: vec![0, 255] };
        let s = OverlayStyle { mask_alpha: 0.5, mask_rgb: [200, 0, 0], ..OverlayStyle::default() };
        let o = blend_mask(&frame, &mask, &s);
        assert_eq!(&o.data[..3], &[100, 100, 100]);
        assert_eq!(&o.data[3..], &[150, 50, 50]);
    }

    #[test]
    fn overlay_draws_segments_and_arrow() {
        let frame = RgbImage::new(160, 120);
        let mask = GrayImage { width: 160, height: 120, data: vec![0; 160 * 120] };
        let seg = Segment { x1: 10.0, y1: 100.0, x2: 150.0, y2: 100.0 };
        let c =
            ContourSummary { centroid_px: [80.0, 100.0], bbox_px: [10, 99, 141, 2], n_points: 4, segment: Some(seg) };
        let g = Guidance {
            t_s: 0.0,
            line_seen: true,
            direction: TrackingSignal::Straight,
            waypoint_px: Some([120.0, 30.0]),
            psi_deg: 3.0,
        };
        let o = detection_overlay(&frame, &mask, &[c], &g, &OverlayStyle::default(), "t").unwrap();
        let px = |x: usize, y: usize| &o.data[(y * 160 + x) * 3..(y * 160 + x) * 3 + 3];
        assert_eq!(px(80, 100), &[255, 255, 0], "segment colour on the line");
        assert_eq!(px(80, 60), &[255, 0, 255], "centre cross");
        assert_eq!(px(120, 30), &[255, 0, 255], "waypoint marker");
        assert_eq!(px(5, 115), &[0, 0, 0], "untouched background");
    }
}

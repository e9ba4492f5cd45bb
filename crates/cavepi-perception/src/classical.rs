//! The classical detectors by name: `perception.classical = "red"` (the red-rope threshold,
//! the default) or `"contrast"` (a line of any colour).

use crate::contrast::{contrast_mask, line_regions, LineColourModel, LineContrastConfig};
use crate::rope::{rope_mask, RopeMaskConfig};
use cavepi_core::messages::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

/// Which classical detector makes the line mask.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClassicalKind {
    /// [`contrast_mask`]: local contrast in brightness and colour, then line-shaped regions;
    /// a line of any colour.
    Contrast,
    /// [`rope_mask`]: `r - max(g, b)` and `r` thresholds; red lines only.
    #[default]
    Red,
}

impl ClassicalKind {
    /// The name in configurations and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ClassicalKind::Contrast => "contrast",
            ClassicalKind::Red => "red",
        }
    }

    /// One line for logs, with the detector's parameters.
    pub fn describe(self, red: &RopeMaskConfig, contrast: &LineContrastConfig) -> String {
        match self {
            ClassicalKind::Contrast => format!(
                "classical contrast detector (at {} px wide, background {:.3} of the width, contrast >= max({} x \
                 median, {}), regions >= {:.2} of the width long, <= {:.3} wide, elongation >= {}, straightness >= \
                 {}, line colour {})",
                contrast.work_width_px,
                contrast.background_frac,
                contrast.noise_factor,
                contrast.min_contrast,
                contrast.min_length_frac,
                contrast.max_width_frac,
                contrast.min_elongation,
                contrast.min_axis_ratio,
                match (contrast.track_colour, contrast.track_position) {
                    (true, true) => "learned, the line it is on followed",
                    (true, false) => "learned",
                    (false, _) => "not learned",
                }
            ),
            ClassicalKind::Red => format!(
                "classical red-rope detector (r - max(g, b) >= {}, r >= {}, majority filter {})",
                red.min_redness, red.min_red, red.majority_filter
            ),
        }
    }
}

impl std::str::FromStr for ClassicalKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "contrast" => Ok(ClassicalKind::Contrast),
            "red" => Ok(ClassicalKind::Red),
            _ => Err(format!("`{s}`: expected `contrast` (a line of any colour) or `red` (the red threshold)")),
        }
    }
}

/// A classical detector with its parameters, and what it learned from the frames so far (the
/// contrast detector's [`LineColourModel`], with `track_colour`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ClassicalDetector {
    /// Which detector.
    pub kind: ClassicalKind,
    /// The red threshold's parameters (used by [`ClassicalKind::Red`]).
    pub red: RopeMaskConfig,
    /// The contrast detector's parameters (used by [`ClassicalKind::Contrast`]).
    pub contrast: LineContrastConfig,
    /// The line's colour learned from the frames so far.
    pub model: std::cell::Cell<LineColourModel>,
}

impl ClassicalDetector {
    /// A detector that has seen no frame yet.
    pub fn new(kind: ClassicalKind, red: RopeMaskConfig, contrast: LineContrastConfig) -> Self {
        ClassicalDetector { kind, red, contrast, model: Default::default() }
    }

    /// The 0/255 line mask of `img`, the next frame of a sequence (the contrast detector with
    /// `track_colour` learns the line's colour from it).
    pub fn mask(&self, img: &RgbImage) -> GrayImage {
        if self.kind != ClassicalKind::Contrast || !self.contrast.track_colour {
            return classical_mask(img, self.kind, &self.red, &self.contrast);
        }
        let frame = line_regions(img, &self.contrast);
        let mut model = self.model.get();
        let kept = model.select(&frame, &self.contrast);
        self.model.set(model);
        frame.paint(&kept)
    }

    /// Forgets what the frames taught it: the next frame starts a new sequence.
    pub fn reset(&self) {
        self.model.set(LineColourModel::default());
    }

    /// One line for logs, with the parameters of the detector in use.
    pub fn describe(&self) -> String {
        self.kind.describe(&self.red, &self.contrast)
    }
}

/// The 0/255 line mask of one image by the detector `kind`, learning nothing.
pub fn classical_mask(
    img: &RgbImage,
    kind: ClassicalKind,
    red: &RopeMaskConfig,
    contrast: &LineContrastConfig,
) -> GrayImage {
    match kind {
        ClassicalKind::Contrast => contrast_mask(img, contrast),
        ClassicalKind::Red => rope_mask(img, red),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_pick_the_detector() {
        for k in [ClassicalKind::Contrast, ClassicalKind::Red] {
            assert_eq!(k.name().parse::<ClassicalKind>(), Ok(k));
            assert_eq!(serde_json::to_string(&k).unwrap(), format!("\"{}\"", k.name()));
        }
        assert!("blue".parse::<ClassicalKind>().unwrap_err().contains("expected"));
        // a red band on grey: both see it; a white band: only the contrast detector
        let (w, h) = (160u32, 120u32);
        let band = |rgb: [u8; 3]| {
            let mut img = RgbImage::new(w, h);
            for y in 0..h {
                for x in 0..w {
                    let c = if (50..58).contains(&y) { rgb } else { [100, 100, 100] };
                    img.data[((y * w + x) * 3) as usize..][..3].copy_from_slice(&c);
                }
            }
            img
        };
        let (r, c) = (RopeMaskConfig::default(), LineContrastConfig::default());
        let on = |m: GrayImage| m.data.iter().filter(|&&v| v != 0).count();
        assert!(on(classical_mask(&band([200, 30, 30]), ClassicalKind::Red, &r, &c)) > 1000);
        assert!(on(classical_mask(&band([200, 30, 30]), ClassicalKind::Contrast, &r, &c)) > 1000);
        assert_eq!(on(classical_mask(&band([230, 230, 220]), ClassicalKind::Red, &r, &c)), 0);
        assert!(on(classical_mask(&band([230, 230, 220]), ClassicalKind::Contrast, &r, &c)) > 1000);
        // a detector learns the line's colour from its first frame, keeps it, and forgets it on reset
        let det = ClassicalDetector::new(ClassicalKind::Contrast, r, c);
        assert_eq!(det.model.get().colour, None);
        assert!(on(det.mask(&band([230, 230, 220]))) > 1000);
        let learned = det.model.get().colour.expect("learned from a line through the centre");
        assert!(learned[0] > 0.0, "a white line is brighter than its floor: {learned:?}");
        // a dark band of the same shape is another colour: not the line
        assert_eq!(on(det.mask(&band([30, 30, 30]))), 0);
        assert!(on(ClassicalDetector::new(ClassicalKind::Contrast, r, c).mask(&band([30, 30, 30]))) > 1000);
        det.reset();
        assert_eq!(det.model.get().colour, None);
        // the red threshold learns nothing
        let red = ClassicalDetector::new(ClassicalKind::Red, r, c);
        red.mask(&band([200, 30, 30]));
        assert_eq!(red.model.get().colour, None);
    }
}

//! Down-camera frame to [`LineObservation`]: the mask (a classical detector, or an external
//! [`Segmentation`] such as a network), then the region filter, the forward region of
//! interest and the contours (`cavepi_perception::pipeline::observe`).

use cavepi_core::messages::{GrayImage, LineObservation, RgbImage};
use cavepi_perception::pipeline::ContourConfig;
use cavepi_perception::rope::RopeMaskConfig;
use cavepi_perception::{ClassicalDetector, ClassicalKind, LineContrastConfig};
use serde::{Deserialize, Serialize};

/// The classical perception's parameters, and those of the steps after any mask.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceptionConfig {
    /// Which classical detector makes the mask: `red` (the red-rope threshold of `rope`, the
    /// default) or `contrast` (a line of any colour, with `contrast`'s parameters).
    pub classical: ClassicalKind,
    /// The contrast detector's parameters.
    pub contrast: LineContrastConfig,
    /// The red threshold's parameters (`classical = "red"`).
    pub rope: RopeMaskConfig,
    /// Edges, contours and line fits.
    pub contours: ContourConfig,
    /// Fraction of the down image, from its forward edge, searched for the line (0.4: the
    /// forward 40 %, all ahead of the camera; 1.0: the whole image, the literal Algorithm 1).
    /// See `cavepi_perception::pipeline::forward_roi`.
    pub forward_roi_frac: f64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            classical: ClassicalKind::default(),
            contrast: LineContrastConfig::default(),
            rope: RopeMaskConfig::default(),
            contours: ContourConfig::default(),
            forward_roi_frac: 0.4,
        }
    }
}

impl PerceptionConfig {
    /// The classical detector this configuration names, with its parameters.
    pub fn classical_detector(&self) -> ClassicalDetector {
        ClassicalDetector::new(self.classical, self.rope, self.contrast)
    }
}

/// A down-camera segmenter that replaces the classical detector (for example a network run by
/// `cavepi-onnx`): a frame-sized 0/255 mask per frame. It must be deterministic for the twin
/// to be (the same frame gives the same mask).
pub trait Segmentation {
    /// A short name for logs and errors.
    fn name(&self) -> String;
    /// The 0/255 mask of `image`, `image`'s size.
    fn segment(&mut self, image: &RgbImage) -> Result<GrayImage, String>;
}

/// A segmenter failed on a frame, or gave a mask that does not fit it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("perception ({name}) failed: {why}")]
pub struct PerceptionError {
    /// The segmenter's name.
    pub name: String,
    /// What went wrong.
    pub why: String,
}

/// Frames to observations (see the module docs). The classical contrast detector learns the
/// line's colour from the frames it sees, so one `Perception` serves one camera stream.
#[derive(Debug)]
pub struct Perception {
    cfg: PerceptionConfig,
    classical: ClassicalDetector,
}

impl Perception {
    /// Perception with `cfg`'s classical detector.
    pub fn new(cfg: &PerceptionConfig) -> Self {
        Self { cfg: cfg.clone(), classical: cfg.classical_detector() }
    }

    /// The same with `classical` as the detector (a command-line choice over the config's).
    pub fn with_classical(cfg: &PerceptionConfig, classical: ClassicalDetector) -> Self {
        Self { cfg: cfg.clone(), classical }
    }

    /// The configuration.
    pub fn config(&self) -> &PerceptionConfig {
        &self.cfg
    }

    /// The classical detector (used when no segmenter is given).
    pub fn classical(&self) -> &ClassicalDetector {
        &self.classical
    }

    /// The mask of `image`: `segmenter`'s, checked to be the frame's size, or the classical
    /// detector's. A frame whose pixels do not fill its size is refused.
    pub fn mask(
        &mut self,
        image: &RgbImage,
        segmenter: Option<&mut (dyn Segmentation + '_)>,
    ) -> Result<GrayImage, PerceptionError> {
        let expected = image.width as usize * image.height as usize * 3;
        if image.width == 0 || image.height == 0 || image.data.len() != expected {
            let why = format!(
                "a {}x{} RGB frame needs {expected} bytes, got {}",
                image.width,
                image.height,
                image.data.len()
            );
            let name = segmenter.map_or_else(|| self.classical.kind.name().to_string(), |s| s.name());
            return Err(PerceptionError { name, why });
        }
        let Some(s) = segmenter else {
            return Ok(self.classical.mask(image));
        };
        let m = s.segment(image).map_err(|why| PerceptionError { name: s.name(), why })?;
        if (m.width, m.height) != (image.width, image.height) || m.data.len() != m.width as usize * m.height as usize {
            let why = format!("returned a {}x{} mask for a {}x{} frame", m.width, m.height, image.width, image.height);
            return Err(PerceptionError { name: s.name(), why });
        }
        Ok(m)
    }

    /// A mask to the observation the planner reads, stamped `t_capture_s` (when the frame was
    /// taken) and `t_s` (when the result reaches the planner).
    pub fn observe_mask(&self, mask: &GrayImage, t_capture_s: f64, t_s: f64) -> LineObservation {
        cavepi_perception::pipeline::observe(mask, &self.cfg.contours, self.cfg.forward_roi_frac, t_capture_s, t_s)
    }

    /// [`Perception::mask`] then [`Perception::observe_mask`]: the mask and the observation.
    pub fn observe(
        &mut self,
        image: &RgbImage,
        segmenter: Option<&mut (dyn Segmentation + '_)>,
        t_capture_s: f64,
        t_s: f64,
    ) -> Result<(GrayImage, LineObservation), PerceptionError> {
        let mask = self.mask(image, segmenter)?;
        let obs = self.observe_mask(&mask, t_capture_s, t_s);
        Ok((mask, obs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grey floor with a red band along the image's u axis (the vehicle's forward
    /// direction in the down camera), `band_px` wide, through the centre.
    fn frame(w: u32, h: u32, band_px: u32) -> RgbImage {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        for v in 0..h {
            for _u in 0..w {
                let on = v.abs_diff(h / 2) < band_px / 2;
                data.extend_from_slice(if on { &[200, 30, 30] } else { &[90, 90, 90] });
            }
        }
        RgbImage { width: w, height: h, data }
    }

    struct Fixed(GrayImage);
    impl Segmentation for Fixed {
        fn name(&self) -> String {
            "fixed".into()
        }
        fn segment(&mut self, _: &RgbImage) -> Result<GrayImage, String> {
            Ok(self.0.clone())
        }
    }

    #[test]
    fn classical_red_line_is_seen_ahead() {
        let mut p = Perception::new(&PerceptionConfig::default());
        let (mask, obs) = p.observe(&frame(160, 120, 10), None, 1.0, 1.25).unwrap();
        assert!(mask.data.iter().filter(|&&v| v > 0).count() > 100 * 8);
        assert_eq!((obs.t_capture_s, obs.t_s, obs.width_px, obs.height_px), (1.0, 1.25, 160, 120));
        assert!(!obs.regions.is_empty(), "{obs:?}");
        // a floor without the line gives nothing
        let (_, empty) = p.observe(&frame(160, 120, 0), None, 2.0, 2.0).unwrap();
        assert!(empty.regions.is_empty() && empty.contours.is_empty());
    }

    #[test]
    fn a_segmenter_replaces_the_classical_mask_and_is_checked() {
        let img = frame(160, 120, 10);
        let mut p = Perception::new(&PerceptionConfig::default());
        // an all-zero mask from the segmenter: the red line is not seen
        let mut zero = Fixed(GrayImage { width: 160, height: 120, data: vec![0; 160 * 120] });
        let (_, obs) = p.observe(&img, Some(&mut zero), 0.0, 0.0).unwrap();
        assert!(obs.regions.is_empty());
        let mut wrong = Fixed(GrayImage { width: 80, height: 60, data: vec![0; 80 * 60] });
        let e = p.observe(&img, Some(&mut wrong), 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("80x60 mask for a 160x120 frame"), "{e}");
        struct Failing;
        impl Segmentation for Failing {
            fn name(&self) -> String {
                "net".into()
            }
            fn segment(&mut self, _: &RgbImage) -> Result<GrayImage, String> {
                Err("out of memory".into())
            }
        }
        let e = p.observe(&img, Some(&mut Failing), 0.0, 0.0).unwrap_err();
        assert_eq!(e, PerceptionError { name: "net".into(), why: "out of memory".into() });
        // a frame short of its pixels is refused before any detector sees it
        let short = RgbImage { width: 160, height: 120, data: vec![0; 100] };
        let e = p.observe(&short, None, 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("160x120 RGB frame needs 57600 bytes, got 100"), "{e}");
        let empty = RgbImage { width: 0, height: 0, data: vec![] };
        assert!(p.observe(&empty, Some(&mut zero), 0.0, 0.0).is_err());
    }
}

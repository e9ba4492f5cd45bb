//! cavepi-perception: from a down-camera image (or a segmentation mask) to the contour
//! summaries the planner follows.
//!
//! Scope:
//! * [`mod@canny`]: `cv2.Canny` (aperture 3, L1 gradient) reproduced exactly, because the
//!   deployed post-processing runs it on the mask and the contours depend on where each
//!   edge pixel lands.
//! * [`contours`]: `cv2.findContours(RETR_EXTERNAL, CHAIN_APPROX_SIMPLE)` by Suzuki-Abe
//!   border following, with OpenCV's start points, traversal and output order, plus
//!   `cv2.boundingRect` and `cv2.moments` (m00, m10, m01) for contours.
//! * [`linefit`]: the `np.polyfit(x, y, 1)` segment per contour.
//! * [`pipeline`]: the deployed mask -> summaries chain ([`summarise_mask`]).
//! * [`contrast`]: the classical line detector of any colour ([`contrast_mask`]): local
//!   contrast against the background, then only regions shaped like a line.
//! * [`rope`]: the red-rope threshold ([`rope_mask`], [`detect`]), for red lines.
//! * [`classical`]: which of the two makes the mask ([`ClassicalKind`]).
//! * [`odometry`]: the floor's motion between two frames by phase correlation (visual
//!   odometry for the dive's survey).
//!
//! Everything is a pure function of its inputs: no I/O, clocks or threads, so the twin
//! stays reproducible and the functions can run inside replay and tests.
//!
//! Intentional limitations:
//! * only the parameter combinations the deployed code uses are supported (Canny with
//!   aperture 3 and the L1 norm; external contours with simple chains);
//! * OpenCV's IPP-accelerated Canny (used by some builds when running single-threaded)
//!   is not modelled; the result matches OpenCV's own implementation;
//! * zero-area contours get the mean of their points as centroid where the reference
//!   drops the centroid (see [`pipeline`]); vertical contours get a vertical segment where
//!   `np.polyfit` is rank deficient (see [`linefit`]).
//!
//! Odd inputs (empty images, 1x1 images, all-white images, pixel buffers shorter than the
//! stated size) give empty or all-zero results, never a panic.
#![deny(missing_docs)]

pub mod canny;
pub mod classical;
pub mod contours;
pub mod contrast;
pub mod linefit;
pub mod odometry;
pub mod pipeline;
pub mod rope;

pub use canny::canny;
pub use classical::{classical_mask, ClassicalDetector, ClassicalKind};
pub use contours::{
    bounding_rect, find_external_contours, find_external_contours_approx, moments, ChainApprox, Contour, Moments,
};
pub use contrast::{contrast_mask, LineContrastConfig};
pub use linefit::{fit_segment, polyfit1, LineFit};
pub use pipeline::{sorted_edge_contours, summarise_contour, summarise_mask, ContourConfig};
pub use rope::{detect, rope_mask, RopeMaskConfig};

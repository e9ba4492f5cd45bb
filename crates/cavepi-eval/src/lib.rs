//! cavepi-eval: what a mission's numbers mean and how they look.
//!
//! * [`stats`]: summary statistics (mean, standard deviation, 95th percentile, maximum)
//!   with the conventions `summary.json` states.
//! * [`plots`]: PNG plots (time series and a top view of the line and the path) drawn with
//!   plotters and an embedded DejaVu Sans font, so they render the same on any machine.
//! * [`overlay`]: the detector's annotated frame (mask, fitted lines, centre, waypoint arrow).
//! * [`images`]: PNG/JPEG in and PNG out for frames and masks.
//! * [`confusion`]: pixel counts of a mask against the truth, and IoU, precision, recall.
//! * [`video`]: frames from image files, folders of them and videos (through ffmpeg).
#![deny(missing_docs)]

pub mod confusion;
pub mod estimator;
pub mod images;
pub mod overlay;
pub mod plots;
pub mod stats;
pub mod video;

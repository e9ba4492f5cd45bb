//! Writing camera frames and masks as PNG, for people to look at.

use cavepi_core::messages::{GrayImage, RgbImage};
use std::io::BufWriter;
use std::path::Path;

/// Writing a PNG failed.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ImageError {
    /// The file.
    pub file: String,
    /// What went wrong.
    pub message: String,
}

fn write(path: &Path, w: u32, h: u32, color: png::ColorType, data: &[u8]) -> Result<(), ImageError> {
    let e = |m: String| ImageError { file: path.display().to_string(), message: m };
    let f = std::fs::File::create(path).map_err(|x| e(x.to_string()))?;
    let mut enc = png::Encoder::new(BufWriter::new(f), w, h);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(|x| e(x.to_string()))?;
    wr.write_image_data(data).map_err(|x| e(x.to_string()))
}

/// Saves an RGB image.
pub fn save_rgb(path: &Path, img: &RgbImage) -> Result<(), ImageError> {
    write(path, img.width, img.height, png::ColorType::Rgb, &img.data)
}

/// Saves a grey image.
pub fn save_gray(path: &Path, img: &GrayImage) -> Result<(), ImageError> {
    write(path, img.width, img.height, png::ColorType::Grayscale, &img.data)
}

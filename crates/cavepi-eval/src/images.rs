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

fn open(path: &Path) -> Result<image::DynamicImage, ImageError> {
    let e = |m: String| ImageError { file: path.display().to_string(), message: m };
    let reader = image::io::Reader::open(path).map_err(|x| e(x.to_string()))?;
    let reader = reader.with_guessed_format().map_err(|x| e(x.to_string()))?;
    if reader.format().is_none() {
        return Err(e("not a PNG or JPEG image".into()));
    }
    let img = reader.decode().map_err(|x| e(format!("cannot decode: {x}")))?;
    if img.width() == 0 || img.height() == 0 {
        return Err(e("the image is empty (0 pixels)".into()));
    }
    Ok(img)
}

/// Loads a PNG or JPEG as 8-bit RGB (grey is replicated, alpha dropped, 16-bit scaled).
pub fn load_rgb(path: &Path) -> Result<RgbImage, ImageError> {
    let img = open(path)?.into_rgb8();
    Ok(RgbImage { width: img.width(), height: img.height(), data: img.into_raw() })
}

/// Loads a PNG or JPEG as 8-bit grey (colour converted to luma, alpha dropped), e.g. a mask.
pub fn load_gray(path: &Path) -> Result<GrayImage, ImageError> {
    let img = open(path)?.into_luma8();
    Ok(GrayImage { width: img.width(), height: img.height(), data: img.into_raw() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_and_bad_files() {
        let dir = std::env::temp_dir().join(format!("cavepi-eval-images-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rgb = RgbImage { width: 3, height: 2, data: (0..18).map(|i| (i * 13) as u8).collect() };
        let p = dir.join("a.png");
        save_rgb(&p, &rgb).unwrap();
        assert_eq!(load_rgb(&p).unwrap(), rgb);
        let g = GrayImage { width: 2, height: 2, data: vec![0, 255, 7, 0] };
        save_gray(&p, &g).unwrap();
        assert_eq!(load_gray(&p).unwrap(), g);
        let bad = dir.join("bad.png");
        std::fs::write(&bad, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        assert!(load_rgb(&bad).unwrap_err().to_string().contains("bad.png"));
        std::fs::write(&bad, b"hello").unwrap();
        assert!(load_rgb(&bad).is_err());
        assert!(load_rgb(&dir.join("missing.png")).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}

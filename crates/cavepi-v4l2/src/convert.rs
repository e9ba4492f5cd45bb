//! Pixel conversions to RGB8.
//!
//! **YUYV** (packed 4:2:2: `Y0 U Y1 V` for two pixels) is converted exactly as OpenCV's
//! `cv2.cvtColor(img, cv2.COLOR_YUV2RGB_YUYV)` (modules/imgproc/src/color_yuv.simd.hpp): BT.601
//! "video range" (Y 16..235, U/V 16..240 around 128) in 20-bit fixed point,
//!
//! ```text
//! y' = max(Y - 16, 0) * 1220542                       (1.164 * 2^20)
//! R  = sat((y' + 2^19 + 1673527 * (V - 128)) >> 20)   (1.596)
//! G  = sat((y' + 2^19 -  852492 * (V - 128) - 409993 * (U - 128)) >> 20)   (0.813, 0.391)
//! B  = sat((y' + 2^19 + 2116026 * (U - 128)) >> 20)   (2.018)
//! ```
//!
//! with an arithmetic shift and saturation to 0..=255; both pixels of a pair share U and V.
//! `tests/convert_peer.rs` checks it bit for bit against OpenCV on random frames.
//!
//! **MJPG / JPEG** frames are decoded with `image` (jpeg-decoder), which also fills in the
//! default Huffman tables that many UVC cameras leave out of their MJPEG frames.

const SHIFT: u32 = 20;
const CY: i32 = 1_220_542;
const CVR: i32 = 1_673_527;
const CVG: i32 = -852_492;
const CUG: i32 = -409_993;
const CUB: i32 = 2_116_026;
const HALF: i32 = 1 << (SHIFT - 1);

#[inline]
fn sat(v: i32) -> u8 {
    (v >> SHIFT).clamp(0, 255) as u8
}

/// Converts one YUYV frame of `width` x `height` px, rows `stride` bytes apart
/// (`bytesperline`, at least `2 * width`), into `dst` (`width * height * 3` bytes, RGB).
///
/// `width` must be even (YUYV comes in pixel pairs). Returns an error text when the sizes do
/// not fit.
pub fn yuyv_to_rgb(src: &[u8], width: usize, height: usize, stride: usize, dst: &mut [u8]) -> Result<(), String> {
    if !width.is_multiple_of(2) || width == 0 || height == 0 {
        return Err(format!("YUYV frame {width}x{height}: the width must be even and the size non-zero"));
    }
    if stride < 2 * width {
        return Err(format!("YUYV stride {stride} < 2 x width {width}"));
    }
    let need = stride * (height - 1) + 2 * width;
    if src.len() < need {
        return Err(format!("YUYV frame {width}x{height} (stride {stride}) needs {need} bytes, got {}", src.len()));
    }
    if dst.len() != width * height * 3 {
        return Err(format!("RGB buffer of {} bytes for {width}x{height}", dst.len()));
    }
    for (row, out) in dst.chunks_exact_mut(width * 3).enumerate() {
        let line = &src[row * stride..row * stride + 2 * width];
        for (q, o) in line.chunks_exact(4).zip(out.chunks_exact_mut(6)) {
            let (u, v) = (q[1] as i32 - 128, q[3] as i32 - 128);
            let ruv = HALF + CVR * v;
            let guv = HALF + CVG * v + CUG * u;
            let buv = HALF + CUB * u;
            for (k, &y) in [q[0], q[2]].iter().enumerate() {
                let yy = (y as i32 - 16).max(0) * CY;
                o[3 * k] = sat(yy + ruv);
                o[3 * k + 1] = sat(yy + guv);
                o[3 * k + 2] = sat(yy + buv);
            }
        }
    }
    Ok(())
}

/// Decodes one MJPG / JPEG frame to RGB8: `(width, height, pixels)`.
pub fn jpeg_to_rgb(src: &[u8]) -> Result<(u32, u32, Vec<u8>), String> {
    let img = image::load_from_memory_with_format(src, image::ImageFormat::Jpeg)
        .map_err(|e| format!("JPEG decode of a {}-byte frame: {e}", src.len()))?
        .to_rgb8();
    Ok((img.width(), img.height(), img.into_raw()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn video_range_black_white_and_primaries() {
        // black (Y 16) and white (Y 235), no chroma
        let mut dst = [0u8; 6];
        yuyv_to_rgb(&[16, 128, 235, 128], 2, 1, 4, &mut dst).unwrap();
        assert_eq!(dst, [0, 0, 0, 255, 255, 255]);
        // BT.601 red is Y 81, U 90, V 240
        yuyv_to_rgb(&[81, 90, 81, 240], 2, 1, 4, &mut dst).unwrap();
        assert!(dst[0] >= 254 && dst[1] <= 1 && dst[2] <= 1, "{dst:?}");
        // below 16 clamps to black
        yuyv_to_rgb(&[0, 128, 5, 128], 2, 1, 4, &mut dst).unwrap();
        assert_eq!(dst, [0; 6]);
    }

    #[test]
    fn stride_and_size_errors() {
        // 2x2 with 2 bytes of row padding
        let src = [16, 128, 16, 128, 9, 9, 235, 128, 235, 128];
        let mut dst = [1u8; 12];
        yuyv_to_rgb(&src, 2, 2, 6, &mut dst).unwrap();
        assert_eq!(&dst[..6], &[0; 6]);
        assert_eq!(&dst[6..], &[255; 6]);
        assert!(yuyv_to_rgb(&src[..9], 2, 2, 6, &mut dst).unwrap_err().contains("needs 10 bytes"));
        assert!(yuyv_to_rgb(&src, 3, 1, 6, &mut [0; 9]).unwrap_err().contains("even"));
        assert!(yuyv_to_rgb(&src, 2, 2, 3, &mut dst).unwrap_err().contains("stride"));
        assert!(yuyv_to_rgb(&src, 2, 2, 6, &mut [0; 11]).unwrap_err().contains("RGB buffer"));
    }

    #[test]
    fn jpeg_round_trip_and_garbage() {
        let mut img = image::RgbImage::new(16, 8);
        for (x, _, p) in img.enumerate_pixels_mut() {
            *p = image::Rgb([(x * 16) as u8, 100, 200]);
        }
        let mut jpg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 95).encode_image(&img).unwrap();
        let (w, h, rgb) = jpeg_to_rgb(&jpg).unwrap();
        assert_eq!((w, h, rgb.len()), (16, 8, 16 * 8 * 3));
        let max = rgb.iter().zip(img.as_raw()).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        assert!(max < 12, "JPEG round trip off by {max}");
        assert!(jpeg_to_rgb(&[0xff, 0xd8, 1, 2, 3]).unwrap_err().contains("JPEG decode"));
    }
}

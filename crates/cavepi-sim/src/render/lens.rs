//! Lens distortion: the scene rendered through a wider pinhole and resampled through the lens.

use cavepi_core::frames::Pinhole;
use cavepi_core::messages::GrayImage;

/// A distorting lens: the camera as asked for, the wider pinhole the scene is rendered
/// through, and where each output pixel's ray falls in that pinhole image.
pub(super) struct Lens {
    pub(super) camera: Pinhole,
    pub(super) pinhole: Pinhole,
    /// Per output pixel, its pinhole-image position (px), `None` outside the lens's field.
    source_px: Vec<Option<(f64, f64)>>,
}

impl Lens {
    pub(super) fn new(camera: &Pinhole, k: [f64; 2]) -> Lens {
        let (w, h) = (camera.width_px as usize, camera.height_px as usize);
        let norm = |u: f64, v: f64| [(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px];
        let undist: Vec<Option<[f64; 2]>> = (0..h)
            .flat_map(|v| (0..w).map(move |u| (u, v)))
            .map(|(u, v)| crate::optics::undistort(k, norm(u as f64 + 0.5, v as f64 + 0.5)))
            .collect();
        // the pinhole covers every undistorted ray (barrel: wider than the camera), one pixel
        // margin for bilinear sampling; same focal length, so a pixel keeps its size at the centre
        let (mut xmax, mut ymax) = (0f64, 0f64);
        for x in undist.iter().flatten() {
            (xmax, ymax) = (xmax.max(x[0].abs()), ymax.max(x[1].abs()));
        }
        let half_w = (xmax * camera.fx_px + 2.0).max(camera.cx_px).min(4.0 * w as f64);
        let half_h = (ymax * camera.fy_px + 2.0).max(camera.cy_px).min(4.0 * h as f64);
        let (pw, ph) = ((2.0 * half_w).ceil() as u32, (2.0 * half_h).ceil() as u32);
        let pinhole = Pinhole {
            width_px: pw,
            height_px: ph,
            fx_px: camera.fx_px,
            fy_px: camera.fy_px,
            cx_px: 0.5 * pw as f64,
            cy_px: 0.5 * ph as f64,
        };
        let source_px = undist
            .into_iter()
            .map(|x| x.map(|x| (pinhole.cx_px + pinhole.fx_px * x[0], pinhole.cy_px + pinhole.fy_px * x[1])))
            .collect();
        Lens { camera: *camera, pinhole, source_px }
    }

    /// The pinhole radiance and masks seen through the lens: radiance bilinear, masks from
    /// the nearest pinhole pixel; outside the lens's field black and background.
    pub(super) fn resample(
        &self,
        rgb: &[[f32; 3]],
        mask: &GrayImage,
        classes: &GrayImage,
    ) -> (Vec<[f32; 3]>, GrayImage, GrayImage) {
        let (pw, ph) = (self.pinhole.width_px as usize, self.pinhole.height_px as usize);
        let mut out = vec![[0f32; 3]; self.source_px.len()];
        let mut m = GrayImage::new(self.camera.width_px, self.camera.height_px);
        let mut c = GrayImage::new(self.camera.width_px, self.camera.height_px);
        for (i, src) in self.source_px.iter().enumerate() {
            let Some((x, y)) = *src else { continue };
            let (xi, yi) = (x - 0.5, y - 0.5);
            if !(xi >= 0.0 && yi >= 0.0 && xi < (pw - 1) as f64 && yi < (ph - 1) as f64) {
                continue;
            }
            let (i0, j0) = (xi as usize, yi as usize);
            let (fx, fy) = ((xi - i0 as f64) as f32, (yi - j0 as f64) as f32);
            let at = |i: usize, j: usize| rgb[j * pw + i];
            let (a, b, cc, d) = (at(i0, j0), at(i0 + 1, j0), at(i0, j0 + 1), at(i0 + 1, j0 + 1));
            for ch in 0..3 {
                out[i][ch] = (1.0 - fy) * ((1.0 - fx) * a[ch] + fx * b[ch]) + fy * ((1.0 - fx) * cc[ch] + fx * d[ch]);
            }
            let (nu, nv) = ((x as usize).min(pw - 1), (y as usize).min(ph - 1));
            m.data[i] = mask.data[nv * pw + nu];
            c.data[i] = classes.data[nv * pw + nu];
        }
        (out, m, c)
    }
}

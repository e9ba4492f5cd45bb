//! Labelled image folders, loaded into memory at the training size, and batches from them.
//!
//! A data folder holds an image folder and a mask folder side by side. Accepted names: images
//! in `images/`, `imgs/`, `img/` or `JPEGImages/`; masks in `masks/`, `labels/`, `annotations/`,
//! `gt/` or `SegmentationClass/` (the first that exists wins). Files are `.png`, `.jpg` or
//! `.jpeg`; an image `x.*` is paired with the mask `x.*`, `x_mask.*`, `x-mask.*`, `x_label.*` or
//! `x_gt.*`. Masks may be grey or colour, 8 or 16 bit: a pixel is caveline when any channel is
//! above 0 (lossless files; `cavepi dataset` writes 0 / 255, other tools 0 / 1 or a colour
//! palette) or above half scale for JPEG masks (their compression smears 0 into small values).
//! An image without a mask, an unreadable file or an empty folder is an error naming it.
//!
//! Images are resized to the training size with a bilinear filter, masks with nearest
//! neighbour, and kept as 8-bit RGB (a 256 x 256 sample takes 256 KiB), so a few thousand
//! samples fit in memory and are converted to float per batch.

use std::path::{Path, PathBuf};

use image::imageops::FilterType;
use rayon::prelude::*;

use crate::augment::{augment_crop, sample_rng, Augment};
use crate::error::{Error, Result};

/// Network input normalisation (the names match `cavepi.normalize`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Normalize {
    /// `(2/255) p - 1` (the authors' deployed model).
    Paper,
    /// torchvision's ImageNet mean / std on `p / 255`.
    ImageNet,
}

impl Normalize {
    /// The metadata value.
    pub fn name(self) -> &'static str {
        match self {
            Normalize::Paper => "paper",
            Normalize::ImageNet => "imagenet",
        }
    }
}

/// Order of the input planes (the names match `cavepi.channel_order`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ChannelOrder {
    /// Red, green, blue.
    Rgb,
    /// Blue, green, red (OpenCV frames).
    Bgr,
}

impl ChannelOrder {
    /// The metadata value.
    pub fn name(self) -> &'static str {
        match self {
            ChannelOrder::Rgb => "rgb",
            ChannelOrder::Bgr => "bgr",
        }
    }
}

const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The network input convention.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct InputConvention {
    /// Normalisation.
    pub normalize: Normalize,
    /// Plane order.
    pub channel_order: ChannelOrder,
}

impl InputConvention {
    /// ImageNet statistics on RGB, as torchvision trains.
    pub fn imagenet_rgb() -> Self {
        Self { normalize: Normalize::ImageNet, channel_order: ChannelOrder::Rgb }
    }

    /// The authors' deployed contract (facts section 4): BGR, `(2/255) p - 1`; the default, so
    /// a model we train also drops into the authors' pipeline.
    pub fn paper() -> Self {
        Self { normalize: Normalize::Paper, channel_order: ChannelOrder::Bgr }
    }

    /// An RGB image in [0, 1] (H x W x 3) to the network's CHW planes, appended to `out`.
    pub fn to_chw(&self, rgb01: &[f32], hw: [usize; 2], out: &mut Vec<f32>) {
        let px = hw[0] * hw[1];
        let order = match self.channel_order {
            ChannelOrder::Rgb => [0, 1, 2],
            ChannelOrder::Bgr => [2, 1, 0],
        };
        for c in order {
            out.extend(rgb01.iter().skip(c).step_by(3).take(px).map(|&v| match self.normalize {
                Normalize::Paper => 2.0 * v - 1.0,
                Normalize::ImageNet => (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c],
            }));
        }
    }
}

/// Labelled samples at one size.
#[derive(Debug, Clone, Default)]
pub struct SegData {
    /// `[H, W]` of every sample.
    pub hw: [usize; 2],
    /// 8-bit RGB, H x W x 3, per sample.
    pub images: Vec<Vec<u8>>,
    /// 0 / 1 per pixel, per sample.
    pub masks: Vec<Vec<u8>>,
    /// Where each sample came from.
    pub names: Vec<PathBuf>,
}

impl SegData {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    /// No samples.
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    /// Fraction of caveline pixels over all masks.
    pub fn line_fraction(&self) -> f64 {
        let total: usize = self.masks.iter().map(|m| m.len()).sum();
        let line: usize = self.masks.iter().map(|m| m.iter().filter(|&&v| v > 0).count()).sum();
        line as f64 / total.max(1) as f64
    }

    /// Append `other` (same size).
    pub fn extend(&mut self, other: SegData) {
        self.images.extend(other.images);
        self.masks.extend(other.masks);
        self.names.extend(other.names);
    }

    /// Split off every `k`-th sample (from index `k - 1`) into a second set.
    pub fn split_every(self, k: usize) -> (SegData, SegData) {
        let k = k.max(2);
        let (mut a, mut b) =
            (SegData { hw: self.hw, ..Default::default() }, SegData { hw: self.hw, ..Default::default() });
        for (i, ((im, m), n)) in self.images.into_iter().zip(self.masks).zip(self.names).enumerate() {
            let dst = if (i + 1).is_multiple_of(k) { &mut b } else { &mut a };
            dst.images.push(im);
            dst.masks.push(m);
            dst.names.push(n);
        }
        (a, b)
    }

    /// One batch of `indices`: network input `[N, 3, H, W]`, the float target `[N, 1, H, W]`
    /// and the 0/1 truth. `aug`: `(augmentation, seed, epoch)`, or none for validation.
    pub fn batch(
        &self,
        indices: &[usize],
        conv: &InputConvention,
        aug: Option<(&Augment, u64, usize)>,
    ) -> (Vec<f32>, Vec<f32>, Vec<u8>) {
        self.batch_cropped(indices, conv, aug, None)
    }

    /// [`SegData::batch`] of random `crop` windows (`[H, W]`, each no larger than [`SegData::hw`]):
    /// tensors of `[N, 3, crop H, crop W]`. With `aug`, each sample's window is drawn from its
    /// own generator ([`crate::augment::augment_crop`]); without (validation), the crop is
    /// ignored and the samples are whole.
    pub fn batch_cropped(
        &self,
        indices: &[usize],
        conv: &InputConvention,
        aug: Option<(&Augment, u64, usize)>,
        crop: Option<[usize; 2]>,
    ) -> (Vec<f32>, Vec<f32>, Vec<u8>) {
        let hw = self.hw;
        let out_hw = match (aug, crop) {
            (Some(_), Some(c)) => c,
            _ => hw,
        };
        let per: Vec<(Vec<f32>, Vec<u8>)> = indices
            .par_iter()
            .map(|&i| {
                let (img, mask) = match aug {
                    Some((a, seed, epoch)) => {
                        augment_crop(a, &self.images[i], &self.masks[i], hw, crop, &mut sample_rng(seed, epoch, i))
                    }
                    None => (self.images[i].iter().map(|&p| p as f32 / 255.0).collect(), self.masks[i].clone()),
                };
                let mut x = Vec::with_capacity(img.len());
                conv.to_chw(&img, out_hw, &mut x);
                (x, mask)
            })
            .collect();
        let mut x = Vec::with_capacity(per.len() * 3 * out_hw[0] * out_hw[1]);
        let mut truth = Vec::with_capacity(per.len() * out_hw[0] * out_hw[1]);
        for (xi, mi) in per {
            x.extend(xi);
            truth.extend(mi);
        }
        let target = truth.iter().map(|&v| v as f32).collect();
        (x, target, truth)
    }
}

const IMAGE_DIRS: [&str; 4] = ["images", "imgs", "img", "JPEGImages"];
const MASK_DIRS: [&str; 5] = ["masks", "labels", "annotations", "gt", "SegmentationClass"];
const EXTS: [&str; 3] = ["png", "jpg", "jpeg"];
const MASK_SUFFIXES: [&str; 5] = ["", "_mask", "-mask", "_label", "_gt"];

fn has_ext(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| EXTS.contains(&e.to_ascii_lowercase().as_str()))
}

/// The (image, mask) pairs of one data folder, sorted by image file name.
pub fn pairs(dir: &Path) -> Result<Vec<(PathBuf, PathBuf)>> {
    let find = |names: &[&str]| names.iter().map(|n| dir.join(n)).find(|p| p.is_dir());
    let bad = |message: String| Error::Data { path: dir.to_path_buf(), message };
    let img_dir =
        find(&IMAGE_DIRS).ok_or_else(|| bad(format!("no image folder (one of {})", IMAGE_DIRS.join(", "))))?;
    let mask_dir = find(&MASK_DIRS).ok_or_else(|| bad(format!("no mask folder (one of {})", MASK_DIRS.join(", "))))?;
    let mut images: Vec<PathBuf> = std::fs::read_dir(&img_dir)
        .map_err(Error::io(&img_dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && has_ext(p))
        .collect();
    images.sort();
    if images.is_empty() {
        return Err(bad(format!("{} holds no .png/.jpg images", img_dir.display())));
    }
    images
        .into_iter()
        .map(|img| {
            let stem = img.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
            MASK_SUFFIXES
                .iter()
                .flat_map(|suf| EXTS.iter().map(|e| format!("{stem}{suf}.{e}")).collect::<Vec<_>>())
                .map(|n| mask_dir.join(n))
                .find(|p| p.is_file())
                .map(|m| (img.clone(), m))
                .ok_or_else(|| Error::Data {
                    path: img.clone(),
                    message: format!(
                        "no mask for it in {} (tried {stem}.png, {stem}_mask.png, ...)",
                        mask_dir.display()
                    ),
                })
        })
        .collect()
}

fn decode(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|e| Error::Image { path: path.to_path_buf(), message: e.to_string() })
}

/// Load one (image, mask) pair at `hw`.
pub fn load_pair(img: &Path, mask: &Path, hw: [usize; 2]) -> Result<(Vec<u8>, Vec<u8>)> {
    let [h, w] = hw;
    let im = decode(img)?.to_rgb8();
    let mk = decode(mask)?;
    if (im.width(), im.height()) != (mk.width(), mk.height()) {
        return Err(Error::Data {
            path: mask.to_path_buf(),
            message: format!(
                "mask is {}x{} but its image {} is {}x{}",
                mk.width(),
                mk.height(),
                img.display(),
                im.width(),
                im.height()
            ),
        });
    }
    let jpeg = mask.extension().and_then(|e| e.to_str()).is_some_and(|e| !e.eq_ignore_ascii_case("png"));
    // any channel above the threshold, on 16-bit channels so 16-bit masks keep their values
    let threshold: u16 = if jpeg { 32767 } else { 0 };
    let mk16 = mk.to_rgb16();
    let bin: Vec<u8> = mk16.pixels().map(|p| u8::from(p.0.iter().any(|&v| v > threshold))).collect();
    let bin = image::GrayImage::from_raw(mk16.width(), mk16.height(), bin)
        .ok_or_else(|| Error::Data { path: mask.to_path_buf(), message: "mask buffer size".into() })?;
    let (w32, h32) = (w as u32, h as u32);
    let im = if (im.width(), im.height()) == (w32, h32) {
        im
    } else {
        image::imageops::resize(&im, w32, h32, FilterType::Triangle)
    };
    let bin = if (bin.width(), bin.height()) == (w32, h32) {
        bin
    } else {
        image::imageops::resize(&bin, w32, h32, FilterType::Nearest)
    };
    Ok((im.into_raw(), bin.into_raw()))
}

/// Load every pair of the folders `dirs` at `hw` (`[H, W]`), in folder then file-name order.
pub fn load_folders(dirs: &[PathBuf], hw: [usize; 2]) -> Result<SegData> {
    if dirs.is_empty() {
        return Err(Error::Config("no data folder given".into()));
    }
    let mut all = Vec::new();
    for d in dirs {
        all.extend(pairs(d)?);
    }
    let loaded: Vec<(Vec<u8>, Vec<u8>)> = all.par_iter().map(|(i, m)| load_pair(i, m, hw)).collect::<Result<_>>()?;
    let (images, masks) = loaded.into_iter().unzip();
    Ok(SegData { hw, images, masks, names: all.into_iter().map(|(i, _)| i).collect() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imagenet_and_paper_planes() {
        let rgb = [1.0f32, 0.5, 0.0];
        let mut out = Vec::new();
        InputConvention::imagenet_rgb().to_chw(&rgb, [1, 1], &mut out);
        let want = [(1.0 - 0.485) / 0.229, (0.5 - 0.456) / 0.224, (0.0 - 0.406) / 0.225];
        assert!(out.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{out:?}");
        out.clear();
        InputConvention { normalize: Normalize::Paper, channel_order: ChannelOrder::Bgr }.to_chw(
            &rgb,
            [1, 1],
            &mut out,
        );
        assert_eq!(out, vec![-1.0, 0.0, 1.0]);
    }

    #[test]
    fn folder_layouts_and_errors() {
        let d = std::env::temp_dir().join(format!("cavepi-train-data-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(d.join("imgs")).unwrap();
        std::fs::create_dir_all(d.join("labels")).unwrap();
        // an image 8x4 and a colour mask with values 0 / 1 under another name
        let img = image::RgbImage::from_fn(8, 4, |x, y| image::Rgb([x as u8 * 30, y as u8 * 60, 7]));
        img.save(d.join("imgs/a.png")).unwrap();
        let mask = image::RgbImage::from_fn(8, 4, |x, _| image::Rgb([0, u8::from(x == 3), 0]));
        mask.save(d.join("labels/a_mask.png")).unwrap();
        let data = load_folders(std::slice::from_ref(&d), [4, 8]).unwrap();
        assert_eq!(data.len(), 1);
        assert_eq!(data.masks[0].iter().filter(|&&v| v == 1).count(), 4);
        assert_eq!(data.masks[0][3], 1);
        assert_eq!(&data.images[0][..3], &[0, 0, 7]);
        // resized to half: nearest keeps a 0/1 mask
        let half = load_folders(std::slice::from_ref(&d), [2, 4]).unwrap();
        assert!(half.masks[0].iter().all(|&v| v <= 1));
        // an image without a mask names the image
        img.save(d.join("imgs/b.png")).unwrap();
        let e = load_folders(std::slice::from_ref(&d), [4, 8]).unwrap_err().to_string();
        assert!(e.contains("b.png") && e.contains("no mask"), "{e}");
        // a folder without the layout
        let e = load_folders(&[d.join("imgs")], [4, 8]).unwrap_err().to_string();
        assert!(e.contains("no image folder"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn split_every_kth() {
        let data = SegData {
            hw: [1, 1],
            images: (0..10).map(|i| vec![i as u8; 3]).collect(),
            masks: vec![vec![0]; 10],
            names: (0..10).map(|i| PathBuf::from(format!("{i}"))).collect(),
        };
        let (a, b) = data.split_every(5);
        assert_eq!((a.len(), b.len()), (8, 2));
        assert_eq!(b.names, vec![PathBuf::from("4"), PathBuf::from("9")]);
    }
}

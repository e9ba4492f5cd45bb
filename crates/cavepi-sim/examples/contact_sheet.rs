//! A contact sheet of what the twin renders: for every built-in world, frames over its line
//! (the world's own renderer: the physical model where it has `[optics]`) beside their class
//! masks (docs/rendering.md has the colours).
//!
//! `cargo run --release -p cavepi-sim --example contact_sheet -- docs/contact-sheet.png`

use cavepi_core::messages::RgbImage;
use cavepi_sim::render::render_on_line;
use cavepi_sim::sensors::CameraParams;
use cavepi_sim::world::{World, BUILTIN_WORLDS};

/// Colour of each class id in the sheet's mask tiles.
const PALETTE: [[u8; 3]; 11] = [
    [0, 0, 0],       // background
    [255, 255, 255], // caveline
    [255, 220, 0],   // arrow
    [0, 220, 255],   // cookie
    [150, 90, 40],   // root
    [60, 200, 60],   // moss
    [255, 120, 0],   // other rope
    [230, 0, 230],   // crack
    [40, 80, 255],   // tank edge
    [70, 70, 70],    // wall
    [110, 110, 150], // ceiling
];

/// (fraction of the line, lateral offset m, yaw offset rad) of each frame of a row.
const SHOTS: [(f64, f64, f64); 2] = [(0.08, 0.1, 0.3), (0.57, -0.15, -0.5)];

fn main() {
    let out = std::env::args().nth(1).unwrap_or_else(|| "docs/contact-sheet.png".into());
    let (tw, th) = (160u32, 120u32);
    let cam = CameraParams { width_px: tw, height_px: th, ..CameraParams::default() };
    let cols = 2 * SHOTS.len() as u32;
    let rows = BUILTIN_WORLDS.len() as u32;
    let mut sheet = RgbImage::new(cols * tw, rows * th);
    for (row, (name, _)) in BUILTIN_WORLDS.iter().enumerate() {
        let world = World::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        for (k, (frac, lat, yaw)) in SHOTS.iter().enumerate() {
            let r = render_on_line(&world, &cam, *frac, *lat, *yaw, Some(17 + k as u64));
            for v in 0..th {
                for u in 0..tw {
                    let i = (v * tw + u) as usize;
                    let img = &r.image.data[3 * i..3 * i + 3];
                    let c = PALETTE[(r.class_mask.data[i] as usize).min(PALETTE.len() - 1)];
                    let (y, x0, x1) = (row as u32 * th + v, 2 * k as u32 * tw + u, (2 * k as u32 + 1) * tw + u);
                    for (x, px) in [(x0, img), (x1, &c[..])] {
                        let j = 3 * (y * sheet.width + x) as usize;
                        sheet.data[j..j + 3].copy_from_slice(px);
                    }
                }
            }
        }
        println!("row {row}: {name}");
    }
    cavepi_eval::images::save_rgb(std::path::Path::new(&out), &sheet).expect("write the sheet");
    println!("wrote {out} ({} x {})", sheet.width, sheet.height);
}

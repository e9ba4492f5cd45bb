//! The perception thread: the latest down-camera frame through the autonomy's
//! [`Perception`] (with an external segmenter, such as a network, or the classical detector),
//! each result to the control loop.

use crate::camera::Latest;
use crate::clock::SharedClock;
use crate::control::Perceived;
use anyhow::Result;
use cavepi_autonomy::{Perception, Segmentation, StepObserver};
use serde_json::json;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// A segmenter the perception thread can own.
pub type BoxedSegmentation = Box<dyn Segmentation + Send>;

/// An observer the perception thread and the control loop share (a dive record): frames from
/// the one, ticks from the other.
pub type SharedObserver = Arc<Mutex<dyn StepObserver + Send>>;

/// Several shared observers as one (a dive record and a survey): each is shown every frame
/// and every tick, in the order given.
pub struct Observers(pub Vec<SharedObserver>);

impl StepObserver for Observers {
    fn frame(
        &mut self,
        t_s: f64,
        image: &cavepi_core::messages::RgbImage,
        obs: &cavepi_core::messages::LineObservation,
    ) {
        for o in &self.0 {
            o.lock().unwrap_or_else(|p| p.into_inner()).frame(t_s, image, obs);
        }
    }

    fn tick(&mut self, tick: &cavepi_autonomy::Tick) {
        for o in &self.0 {
            o.lock().unwrap_or_else(|p| p.into_inner()).tick(tick);
        }
    }

    fn front_frame(&mut self, t_s: f64, image: &cavepi_core::messages::RgbImage) {
        for o in &self.0 {
            o.lock().unwrap_or_else(|p| p.into_inner()).front_frame(t_s, image);
        }
    }
}

/// Spawns the thread `perception`: each new frame of `latest` (stamped on receipt) becomes a
/// [`Perceived`] on `tx`, with the mask's and the contours' wall times, and is shown to
/// `observer` with its observation; a segmenter error is sent as `Err` and ends the thread. It
/// ends when `stop` is set, the camera ends, or the receiver is gone.
pub fn start_perception(
    latest: Arc<Latest>,
    mut perception: Perception,
    mut segmenter: Option<BoxedSegmentation>,
    clock: SharedClock,
    tx: mpsc::Sender<Result<Perceived, String>>,
    stop: Arc<AtomicBool>,
    observer: Option<SharedObserver>,
) -> Result<()> {
    std::thread::Builder::new().name("perception".into()).spawn(move || {
        let mut last = 0u64;
        while !stop.load(Ordering::Relaxed) {
            let Some(f) = latest.take_newer(last, Duration::from_millis(100)) else {
                if latest.ended().is_some() {
                    return;
                }
                continue;
            };
            last = f.seq;
            let t0 = Instant::now();
            let seg = segmenter.as_mut().map(|s| s.as_mut() as &mut dyn Segmentation);
            let res = perception.mask(&f.image, seg).map(|mask| {
                let mask_ms = t0.elapsed().as_secs_f64() * 1e3;
                let t1 = Instant::now();
                let obs = perception.observe_mask(&mask, f.t_recv_s, clock.now_s());
                let contours_ms = t1.elapsed().as_secs_f64() * 1e3;
                let stages_ms = json!({ "mask": mask_ms, "contours": contours_ms, "total": mask_ms + contours_ms });
                if let Some(o) = &observer {
                    o.lock().unwrap_or_else(|p| p.into_inner()).frame(f.t_recv_s, &f.image, &obs);
                }
                Perceived { obs, seq: f.seq, src_t_us: f.src_t_us, stages_ms }
            });
            let failed = res.is_err();
            if tx.send(res.map_err(|e| e.to_string())).is_err() || failed {
                return;
            }
        }
    })?;
    Ok(())
}

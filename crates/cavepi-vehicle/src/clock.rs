//! The run's clock, injected: the wall clock on a vehicle, a hand-driven one in tests.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Seconds since the run started, and waiting for a later time.
pub trait Clock: Send + Sync {
    /// Seconds since the start of the run.
    fn now_s(&self) -> f64;
    /// Returns once `now_s() >= t_s` (at once if it already is).
    fn sleep_until_s(&self, t_s: f64);
}

/// A shared clock.
pub type SharedClock = Arc<dyn Clock>;

/// The monotonic wall clock from an instant.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    t0: Instant,
}

impl WallClock {
    /// A clock that reads 0 now.
    pub fn start() -> Self {
        Self { t0: Instant::now() }
    }
}

impl Clock for WallClock {
    fn now_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    fn sleep_until_s(&self, t_s: f64) {
        let left = t_s - self.now_s();
        if left > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(left));
        }
    }
}

/// A clock that moves only when it is slept on (or set): sleeping until `t` jumps to `t`.
/// The control loop on it runs as fast as the machine allows and gives the same ticks every
/// time.
#[derive(Debug, Default)]
pub struct ManualClock {
    now_bits: AtomicU64,
}

impl ManualClock {
    /// A clock at 0 s.
    pub fn new() -> Self {
        Self::default()
    }

    /// Moves the clock to `t_s` (never backwards).
    pub fn set_s(&self, t_s: f64) {
        let _ = self
            .now_bits
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |b| (t_s > f64::from_bits(b)).then(|| t_s.to_bits()));
    }
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        f64::from_bits(self.now_bits.load(Ordering::SeqCst))
    }

    fn sleep_until_s(&self, t_s: f64) {
        self.set_s(t_s);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_manual_clock_moves_only_forwards_when_slept_on() {
        let c = ManualClock::new();
        assert_eq!(c.now_s(), 0.0);
        c.sleep_until_s(1.5);
        assert_eq!(c.now_s(), 1.5);
        c.sleep_until_s(1.0);
        assert_eq!(c.now_s(), 1.5, "never backwards");
        c.set_s(2.25);
        assert_eq!(c.now_s(), 2.25);
    }

    #[test]
    fn the_wall_clock_waits() {
        let c = WallClock::start();
        let t = c.now_s() + 0.02;
        c.sleep_until_s(t);
        assert!(c.now_s() >= t);
    }
}

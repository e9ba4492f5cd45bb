//! A PID controller whose gains are in physical units and independent of the time step.
//!
//! `u = kp e + ki * integral(e dt) + kd de/dt`, with `dt` passed to every
//! [`Pid::update`] (the caller's simulated or measured time, never a clock read here).
//!
//! * Output clamp `[out_min, out_max]`, in the units of `u`.
//! * Integrator clamp: the integral term `ki * I` is kept within `+/- integral_limit`
//!   (output units), and the integral is held while the output is saturated and the error
//!   would push it further in (conditional integration, the usual anti-windup). In window
//!   mode a held step still slides the window; its newest entry keeps the sum unchanged.
//! * Derivative on the error (the deployed code's choice, facts section 6), by backward
//!   difference. The first update after construction or [`Pid::reset`] has no previous error
//!   and so no derivative term: no kick.
//! * `dt <= 0` (or not finite) is guarded: nothing is integrated, the previous error is kept,
//!   and the last derivative estimate is reused, so no NaN and no division by zero.
//! * The integral uses the trapezoid rule (exact for a ramp), so the same continuous error
//!   gives the same output whatever the step.
//! * [`PidConfig::integral_window`] `Some(n)` reproduces the authors' code, which integrates
//!   only the last `n` samples (their default `n = 10`) instead of the whole history; with a
//!   window the integral's meaning depends on the step, which is why the paper's variant
//!   leaves it `None`.
//!
//! Known limitations (intentional): no derivative filtering and no setpoint weighting; the
//! CavePI loops run at <= 20 Hz on already smoothed signals, and the authors use neither.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Gains and limits of one [`Pid`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PidConfig {
    /// Proportional gain, output units per error unit. Default 1.
    pub kp: f64,
    /// Integral gain, output units per (error unit * s). Default 0.
    pub ki: f64,
    /// Derivative gain, output units per (error unit / s). Default 0.
    pub kd: f64,
    /// Lower output limit, output units. Default `-inf` (unclamped).
    pub out_min: f64,
    /// Upper output limit, output units. Default `+inf` (unclamped).
    pub out_max: f64,
    /// Bound on the magnitude of the integral term `ki * I`, output units. Default `+inf`.
    pub integral_limit: f64,
    /// Integrate only the last `n` samples (the authors' code, `n = 10`); `None` integrates
    /// the whole history. Default `None`.
    pub integral_window: Option<usize>,
}

impl Default for PidConfig {
    fn default() -> Self {
        Self {
            kp: 1.0,
            ki: 0.0,
            kd: 0.0,
            out_min: f64::NEG_INFINITY,
            out_max: f64::INFINITY,
            integral_limit: f64::INFINITY,
            integral_window: None,
        }
    }
}

impl PidConfig {
    /// Gains only, no limits, no window.
    pub fn new(kp: f64, ki: f64, kd: f64) -> Self {
        Self { kp, ki, kd, ..Self::default() }
    }

    /// Sets a symmetric output clamp `[-limit, limit]`.
    pub fn with_output_limit(mut self, limit: f64) -> Self {
        self.out_min = -limit.abs();
        self.out_max = limit.abs();
        self
    }

    /// Sets the output clamp `[out_min, out_max]`.
    pub fn with_output_range(mut self, out_min: f64, out_max: f64) -> Self {
        self.out_min = out_min;
        self.out_max = out_max;
        self
    }

    /// Sets the bound on `|ki * I|`, output units.
    pub fn with_integral_limit(mut self, limit: f64) -> Self {
        self.integral_limit = limit.abs();
        self
    }

    /// Sets the integral window (`None` for the whole history).
    pub fn with_integral_window(mut self, window: Option<usize>) -> Self {
        self.integral_window = window;
        self
    }
}

/// The terms of the last update, for logging and tests.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PidTerms {
    /// `kp * e`, output units.
    pub p: f64,
    /// `ki * I`, output units.
    pub i: f64,
    /// `kd * de/dt`, output units.
    pub d: f64,
    /// The clamped output, output units.
    pub output: f64,
}

/// A PID controller (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Pid {
    cfg: PidConfig,
    /// Integral of the error, error units * s (whole-history mode).
    integral: f64,
    /// The last `n` integral samples `e dt`, error units * s (window mode).
    window: VecDeque<f64>,
    prev_error: Option<f64>,
    /// Last derivative estimate, error units / s.
    last_derivative: f64,
    last: PidTerms,
}

impl Pid {
    /// A controller in its reset state.
    pub fn new(cfg: PidConfig) -> Self {
        Self {
            cfg,
            integral: 0.0,
            window: VecDeque::new(),
            prev_error: None,
            last_derivative: 0.0,
            last: PidTerms::default(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &PidConfig {
        &self.cfg
    }

    /// Forgets the integral, the previous error and the derivative estimate.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.window.clear();
        self.prev_error = None;
        self.last_derivative = 0.0;
        self.last = PidTerms::default();
    }

    /// The terms of the last update.
    pub fn last_terms(&self) -> PidTerms {
        self.last
    }

    /// The current integral `I`, error units * s (the window sum in window mode).
    pub fn integral(&self) -> f64 {
        match self.cfg.integral_window {
            Some(_) => self.window.iter().sum(),
            None => self.integral,
        }
    }

    /// One step: `error` in error units, `dt_s` the time since the previous update, s.
    /// Returns the clamped output.
    pub fn update(&mut self, error: f64, dt_s: f64) -> f64 {
        let c = self.cfg;
        let dt_ok = dt_s.is_finite() && dt_s > 0.0;
        if !error.is_finite() {
            // A bad measurement must not poison the state; hold the last output.
            return self.last.output;
        }

        // Derivative: backward difference; none on the first sample; held when dt <= 0.
        let derivative = match (self.prev_error, dt_ok) {
            (Some(prev), true) => (error - prev) / dt_s,
            (Some(_), false) => self.last_derivative,
            (None, _) => 0.0,
        };

        // Integral sample: trapezoid when the previous error is known, else a rectangle.
        let sample = if dt_ok {
            match self.prev_error {
                Some(prev) => 0.5 * (error + prev) * dt_s,
                None => error * dt_s,
            }
        } else {
            0.0
        };

        let current = self.integral();
        let i_bound = self.i_state_bound();
        let p = c.kp * error;
        let d = c.kd * derivative;
        // Conditional integration: while the output is already saturated (with the integral
        // as it stands) the integral is held if this sample would push it further in.
        let unclamped = p + c.ki * current + d;
        let winding = (unclamped > c.out_max && c.ki * sample > 0.0) || (unclamped < c.out_min && c.ki * sample < 0.0);

        if dt_ok {
            match c.integral_window {
                Some(0) => {}
                Some(n) => {
                    while self.window.len() >= n {
                        self.window.pop_front();
                    }
                    let kept: f64 = self.window.iter().sum();
                    // Held: the newest entry keeps the window's sum where it was.
                    let s = if winding { current - kept } else { sample };
                    self.window.push_back((kept + s).clamp(-i_bound, i_bound) - kept);
                }
                None if winding => {}
                None => self.integral = (self.integral + sample).clamp(-i_bound, i_bound),
            }
            self.prev_error = Some(error);
            self.last_derivative = derivative;
        } else if self.prev_error.is_none() {
            // No elapsed time is known yet, but this error is the reference for the next
            // derivative, so the next step has no kick either.
            self.prev_error = Some(error);
        }

        let i = c.ki * self.integral();
        let output = clamp_output(p + i + d, c.out_min, c.out_max);
        self.last = PidTerms { p, i, d, output };
        output
    }

    /// Bound on `|I|` (error units * s) from the bound on `|ki * I|`.
    fn i_state_bound(&self) -> f64 {
        if self.cfg.ki == 0.0 {
            f64::INFINITY
        } else {
            (self.cfg.integral_limit / self.cfg.ki.abs()).abs()
        }
    }
}

fn clamp_output(u: f64, lo: f64, hi: f64) -> f64 {
    if lo <= hi {
        u.clamp(lo, hi)
    } else {
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn p_only() {
        let mut pid = Pid::new(PidConfig::new(2.0, 0.0, 0.0));
        assert!(close(pid.update(3.0, 0.1), 6.0));
        assert!(close(pid.update(-1.5, 0.1), -3.0));
    }

    #[test]
    fn first_update_has_no_derivative_kick() {
        let mut pid = Pid::new(PidConfig::new(0.0, 0.0, 10.0));
        assert!(close(pid.update(5.0, 0.1), 0.0));
    }

    #[test]
    fn d_responds_to_a_ramp() {
        // e = 2 t: de/dt = 2, so u_D = kd * 2 from the second sample on.
        let mut pid = Pid::new(PidConfig::new(0.0, 0.0, 0.5));
        let dt = 0.05;
        pid.update(0.0, dt);
        for k in 1..20 {
            let u = pid.update(2.0 * k as f64 * dt, dt);
            assert!(close(u, 1.0), "k {k}: {u}");
        }
    }

    #[test]
    fn dt_zero_gives_no_nan_and_keeps_the_reference() {
        let mut pid = Pid::new(PidConfig::new(1.0, 1.0, 1.0));
        let u0 = pid.update(1.0, 0.0);
        assert!(u0.is_finite());
        assert!(close(u0, 1.0)); // P only: nothing integrated, no derivative yet
        let u1 = pid.update(2.0, 0.0);
        assert!(u1.is_finite());
        assert!(close(u1, 2.0));
        assert!(pid.update(1.0, -1.0).is_finite());
        assert!(pid.update(1.0, f64::NAN).is_finite());
        // The next real step differentiates against the last error with a valid dt.
        let u = pid.update(1.5, 0.5);
        assert!(close(pid.last_terms().d, 1.0), "{:?}", pid.last_terms());
        assert!(close(pid.last_terms().i, 0.5 * (1.0 + 1.5) * 0.5));
        assert!(u.is_finite());
        // dt = 0 after a real step reuses that step's derivative estimate.
        assert!(close(pid.update(1.5, 0.0), u));
        assert!(close(pid.last_terms().d, 1.0));
    }

    #[test]
    fn anti_windup_stops_integrating_in_saturation() {
        let cfg = PidConfig::new(1.0, 1.0, 0.0).with_output_limit(2.0);
        let mut pid = Pid::new(cfg);
        // A large error saturates at once; integrating it for 10 s would wind up to 50.
        for _ in 0..100 {
            assert!(close(pid.update(5.0, 0.1), 2.0));
        }
        assert!(pid.integral() < 1.0, "wound up: {}", pid.integral());
        // With the error reversed the output leaves saturation at once.
        let u = pid.update(-1.0, 0.1);
        assert!(u < 0.0, "{u}");
    }

    #[test]
    fn integrator_clamp() {
        let cfg = PidConfig::new(0.0, 2.0, 0.0).with_integral_limit(1.0);
        let mut pid = Pid::new(cfg);
        for _ in 0..100 {
            pid.update(1.0, 0.1);
        }
        assert!(close(pid.last_terms().i, 1.0));
        assert!(close(pid.integral(), 0.5));
    }

    #[test]
    fn integral_window_keeps_only_the_last_n_samples() {
        let mut windowed = Pid::new(PidConfig::new(0.0, 1.0, 0.0).with_integral_window(Some(10)));
        let mut full = Pid::new(PidConfig::new(0.0, 1.0, 0.0));
        let dt = 0.1;
        for _ in 0..50 {
            windowed.update(1.0, dt);
            full.update(1.0, dt);
        }
        assert!(close(windowed.integral(), 10.0 * dt), "{}", windowed.integral());
        assert!(close(full.integral(), 50.0 * dt));
        // Fewer samples than the window: the same as the full history.
        let mut w = Pid::new(PidConfig::new(0.0, 1.0, 0.0).with_integral_window(Some(10)));
        for _ in 0..4 {
            w.update(1.0, dt);
        }
        assert!(close(w.integral(), 0.4));
    }

    #[test]
    fn window_holds_its_sum_in_saturation() {
        // e = 0.6, dt = 1, window 2, output limit 1: 0.6, then 1.2 (out 1.0), then held.
        let cfg = PidConfig::new(0.0, 1.0, 0.0).with_output_limit(1.0).with_integral_window(Some(2));
        let mut pid = Pid::new(cfg);
        assert!(close(pid.update(0.6, 1.0), 0.6));
        for _ in 0..5 {
            assert!(close(pid.update(0.6, 1.0), 1.0));
            assert!(close(pid.integral(), 1.2), "{}", pid.integral());
        }
        // A growing error while saturated is not integrated: the sum stays at 1.2
        // (accepting the trapezoid sample 0.8 would make it 0.6 + 0.8 = 1.4).
        assert!(close(pid.update(1.0, 1.0), 1.0));
        assert!(close(pid.integral(), 1.2), "{}", pid.integral());
        assert!(close(pid.update(0.6, 1.0), 1.0));
        // A reversed error unwinds within a window length (the first trapezoid sample is 0).
        assert!(close(pid.update(-0.6, 1.0), 0.6));
        assert!(close(pid.update(-0.6, 1.0), -0.6));
        assert!(close(pid.update(-0.6, 1.0), -1.0));
    }

    #[test]
    fn gains_are_independent_of_the_step() {
        // e(t) = 3 t on [0, 2] s: P = 6, I = ki * 6, D = kd * 3 at t = 2 for any step.
        let cfg = PidConfig::new(1.5, 0.7, 0.4);
        let run = |dt: f64| {
            let mut pid = Pid::new(cfg);
            let n = (2.0 / dt).round() as usize;
            let mut u = 0.0;
            for k in 0..=n {
                u = pid.update(3.0 * k as f64 * dt, dt);
            }
            u
        };
        let expected = 1.5 * 6.0 + 0.7 * 6.0 + 0.4 * 3.0;
        let (a, b) = (run(0.05), run(0.01));
        assert!((a - expected).abs() < 1e-9, "{a} vs {expected}");
        assert!((b - expected).abs() < 1e-9, "{b} vs {expected}");
    }

    #[test]
    fn reset_forgets_everything() {
        let mut pid = Pid::new(PidConfig::new(1.0, 1.0, 1.0));
        pid.update(1.0, 0.1);
        pid.update(2.0, 0.1);
        pid.reset();
        assert_eq!(pid.integral(), 0.0);
        // No derivative kick after a reset.
        assert!(close(pid.update(5.0, 0.1), 5.0 + 0.5));
    }
}

//! T200-like thrusters: PWM to steady thrust, first-order motor lag, and the body wrench.
//!
//! # Layout (facts sections 1 and 8, converted from the twin's FLU to FRD)
//!
//! | index | thruster | position FRD, m | axis (thrust for PWM > 1500) |
//! |---|---|---|---|
//! | 0 | rear-left (port) | (-0.0906, -0.1435, -0.004) | +x (forward) |
//! | 1 | rear-right (starboard) | (-0.0906, +0.1435, -0.004) | +x |
//! | 2 | front-left (port) vertical | (0, -0.1435, -0.004) | -z (up) |
//! | 3 | front-right (starboard) vertical | (0, +0.1435, -0.004) | -z (up) |
//!
//! The vertical thrusters' axis is `-z` FRD so that a PWM above 1500 pushes the vehicle
//! up, matching ArduSub, where a throttle above 1500 us ascends. With that axis, more
//! thrust on the port vertical than the starboard one gives a positive roll moment K
//! (starboard down), and more thrust on the port rear thruster than the starboard one a
//! positive yaw moment N (turn to starboard).
//!
//! # Thrust curve
//!
//! Blue Robotics' T200 bollard-pull data at 16 V, sampled at these points (kgf; as
//! reproduced in public simulator code and consistent with facts section 10's peaks):
//! 1100 -4.07, 1184 -2.94, 1308 -1.35, 1472 0, 1528 0, 1624 0.87, 1728 2.22, 1840 4.25,
//! 1864 4.71, 1900 5.25. The curve is stored normalised, `s` = PWM distance beyond the
//! dead-band edge over the distance from that edge to the PWM limit, `f = F / F_peak`,
//! and scaled by the facts' peaks (51.485 N forward, 40.207 N reverse; the 16 V data's
//! reverse peak is 39.9 N). Between the data points it is piecewise linear. Between the
//! dead-band edge and the first data point there are no data; a power law
//! `f = f_1 (s / s_1)^k` with `k = 1.35` (the exponent of a power law through the origin
//! and the low data points) is used there. FLAGGED: thrust just past the dead band
//! (e.g. the 1538 us CavePI cruises at, about 0.4 N) rests on that exponent.
//!
//! # Known limitations (intentional)
//! No battery-voltage dependence (16 V curve), no advance-ratio (inflow) effect, no
//! thrust-direction asymmetry beyond the two peaks, the lag is first order on thrust
//! (not on motor speed).

use crate::vehicle::{check_finite, check_non_negative, check_positive, ParamError};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Thruster parameters (FRD positions and axes, PWM curve, lag).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThrusterParams {
    /// Each thruster's position from the hull origin, FRD, m. Default: the table above.
    pub positions_frd_m: [[f64; 3]; 4],
    /// Each thruster's unit thrust axis for PWM > 1500, FRD. Default: +x, +x, -z, -z.
    pub axes_frd: [[f64; 3]; 4],
    /// Thrust at `pwm_max_us`, N. Default 51.485 (facts section 1).
    pub forward_peak_n: f64,
    /// Magnitude of the thrust at `pwm_min_us`, N. Default 40.207 (facts section 1).
    pub reverse_peak_n: f64,
    /// Lower edge of the dead band, us. Default 1472 (facts section 10).
    pub deadband_low_us: f64,
    /// Upper edge of the dead band, us. Default 1528 (facts section 10).
    pub deadband_high_us: f64,
    /// Lowest PWM, us (full reverse). Default 1100.
    pub pwm_min_us: f64,
    /// Highest PWM, us (full forward). Default 1900.
    pub pwm_max_us: f64,
    /// Forward curve: points `(s, F / forward_peak)`, from (0, 0) to (1, 1), increasing.
    /// Default: the 16 V data (module docs).
    pub curve_forward: Vec<[f64; 2]>,
    /// Reverse curve: points `(s, |F| / reverse_peak)`, from (0, 0) to (1, 1), increasing.
    pub curve_reverse: Vec<[f64; 2]>,
    /// Exponent of the power law between the dead-band edge and the first curve point,
    /// dimensionless. FLAGGED estimate. Default 1.35.
    pub near_deadband_exponent: f64,
    /// First-order thrust lag time constant, s. FLAGGED guess. Default 0.1.
    pub lag_time_constant_s: f64,
}

const KGF_FWD_16V: [[f64; 2]; 5] = [[1624.0, 0.87], [1728.0, 2.22], [1840.0, 4.25], [1864.0, 4.71], [1900.0, 5.25]];
const KGF_REV_16V: [[f64; 2]; 3] = [[1308.0, 1.35], [1184.0, 2.94], [1100.0, 4.07]];

impl Default for ThrusterParams {
    fn default() -> Self {
        let (lo, hi, pmin, pmax) = (1472.0, 1528.0, 1100.0, 1900.0);
        let mut fwd = vec![[0.0, 0.0]];
        fwd.extend(KGF_FWD_16V.iter().map(|&[pwm, kgf]| [(pwm - hi) / (pmax - hi), kgf / 5.25]));
        let mut rev = vec![[0.0, 0.0]];
        rev.extend(KGF_REV_16V.iter().map(|&[pwm, kgf]| [(lo - pwm) / (lo - pmin), kgf / 4.07]));
        let (xr, y, z) = (-0.0906, 0.1435, -0.004);
        Self {
            positions_frd_m: [[xr, -y, z], [xr, y, z], [0.0, -y, z], [0.0, y, z]],
            axes_frd: [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0]],
            forward_peak_n: 51.485,
            reverse_peak_n: 40.207,
            deadband_low_us: lo,
            deadband_high_us: hi,
            pwm_min_us: pmin,
            pwm_max_us: pmax,
            curve_forward: fwd,
            curve_reverse: rev,
            near_deadband_exponent: 2.0,
            lag_time_constant_s: 0.1,
        }
    }
}

fn check_curve(field: &str, c: &[[f64; 2]]) -> Result<(), ParamError> {
    let bad = |reason: &str| Err(ParamError::Invalid { field: field.to_string(), reason: reason.to_string() });
    if c.len() < 2 {
        return bad("needs at least two points");
    }
    if c.iter().flatten().any(|v| !v.is_finite()) {
        return Err(ParamError::NotFinite { field: field.to_string() });
    }
    if c[0] != [0.0, 0.0] || c[c.len() - 1] != [1.0, 1.0] {
        return bad("must start at (0, 0) and end at (1, 1)");
    }
    if c.windows(2).any(|w| w[1][0] <= w[0][0] || w[1][1] <= w[0][1]) {
        return bad("must be strictly increasing in s and in thrust");
    }
    Ok(())
}

impl ThrusterParams {
    /// Rejects non-physical values, naming the field.
    pub fn validate(&self) -> Result<(), ParamError> {
        for i in 0..4 {
            for k in 0..3 {
                check_finite("thrusters.positions_frd_m", self.positions_frd_m[i][k])?;
                check_finite("thrusters.axes_frd", self.axes_frd[i][k])?;
            }
            if (Vector3::from(self.axes_frd[i]).norm() - 1.0).abs() > 1e-9 {
                return Err(ParamError::Invalid {
                    field: "thrusters.axes_frd".into(),
                    reason: format!("axis {i} is not a unit vector"),
                });
            }
        }
        check_positive("thrusters.forward_peak_n", self.forward_peak_n)?;
        check_positive("thrusters.reverse_peak_n", self.reverse_peak_n)?;
        check_non_negative("thrusters.lag_time_constant_s", self.lag_time_constant_s)?;
        check_positive("thrusters.near_deadband_exponent", self.near_deadband_exponent)?;
        for (n, v) in [
            ("thrusters.pwm_min_us", self.pwm_min_us),
            ("thrusters.deadband_low_us", self.deadband_low_us),
            ("thrusters.deadband_high_us", self.deadband_high_us),
            ("thrusters.pwm_max_us", self.pwm_max_us),
        ] {
            check_finite(n, v)?;
        }
        if !(self.pwm_min_us < self.deadband_low_us
            && self.deadband_low_us <= 1500.0
            && 1500.0 <= self.deadband_high_us
            && self.deadband_high_us < self.pwm_max_us)
        {
            return Err(ParamError::Invalid {
                field: "thrusters.deadband_low_us".into(),
                reason: "need pwm_min < deadband_low <= 1500 <= deadband_high < pwm_max".into(),
            });
        }
        check_curve("thrusters.curve_forward", &self.curve_forward)?;
        check_curve("thrusters.curve_reverse", &self.curve_reverse)
    }
}

/// The normalised curve `f(s)`, `s` in [0, 1].
fn curve_eval(c: &[[f64; 2]], k: f64, s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    let [s1, f1] = c[1];
    if s < s1 {
        return f1 * (s / s1).powf(k);
    }
    for w in c.windows(2) {
        let ([sa, fa], [sb, fb]) = (w[0], w[1]);
        if s <= sb {
            return fa + (fb - fa) * (s - sa) / (sb - sa);
        }
    }
    1.0
}

/// Steady (bollard) thrust for a PWM, N, signed along the thruster's axis. PWM outside
/// `[pwm_min_us, pwm_max_us]` saturates.
pub fn steady_thrust_n(params: &ThrusterParams, pwm_us: f64) -> f64 {
    let p = params;
    if pwm_us > p.deadband_high_us {
        let s = (pwm_us - p.deadband_high_us) / (p.pwm_max_us - p.deadband_high_us);
        p.forward_peak_n * curve_eval(&p.curve_forward, p.near_deadband_exponent, s)
    } else if pwm_us < p.deadband_low_us {
        let s = (p.deadband_low_us - pwm_us) / (p.deadband_low_us - p.pwm_min_us);
        -p.reverse_peak_n * curve_eval(&p.curve_reverse, p.near_deadband_exponent, s)
    } else {
        0.0
    }
}

/// The four thrusters' present thrust, N (signed along each axis).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ThrusterBank {
    /// Thrust of each thruster along its axis, N.
    pub thrust_n: [f64; 4],
}

impl ThrusterBank {
    /// Advances the first-order lag `T_dot = (T_ss(pwm) - T) / tau` by `dt_s` with the
    /// PWM held: exact solution `T += (T_ss - T)(1 - exp(-dt / tau))`, stable for any dt.
    /// A zero time constant makes the thrust follow the PWM at once.
    pub fn step(&mut self, params: &ThrusterParams, pwm_us: [u16; 4], dt_s: f64) {
        let alpha = if params.lag_time_constant_s > 0.0 {
            1.0 - (-dt_s.max(0.0) / params.lag_time_constant_s).exp()
        } else {
            1.0
        };
        for (t, &pwm) in self.thrust_n.iter_mut().zip(pwm_us.iter()) {
            let ss = steady_thrust_n(params, pwm as f64);
            *t += (ss - *t) * alpha;
        }
    }

    /// The body wrench `[X, Y, Z, K, M, N]` (N, N m) about the hull origin:
    /// `sum F_i a_i` and `sum r_i x F_i a_i`.
    pub fn tau_body(&self, params: &ThrusterParams) -> [f64; 6] {
        let mut f = Vector3::zeros();
        let mut m = Vector3::zeros();
        for i in 0..4 {
            let fi = Vector3::from(params.axes_frd[i]) * self.thrust_n[i];
            f += fi;
            m += Vector3::from(params.positions_frd_m[i]).cross(&fi);
        }
        [f.x, f.y, f.z, m.x, m.y, m.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_valid() {
        ThrusterParams::default().validate().unwrap();
    }

    #[test]
    fn dead_band_gives_zero_and_peaks_match() {
        let p = ThrusterParams::default();
        for pwm in [1472.0, 1480.0, 1500.0, 1520.0, 1528.0] {
            assert_eq!(steady_thrust_n(&p, pwm), 0.0, "pwm {pwm}");
        }
        assert!((steady_thrust_n(&p, 1900.0) - 51.485).abs() < 1e-9);
        assert!((steady_thrust_n(&p, 1100.0) + 40.207).abs() < 1e-9);
        // Saturation beyond the PWM range.
        assert!((steady_thrust_n(&p, 2100.0) - 51.485).abs() < 1e-9);
        assert!((steady_thrust_n(&p, 900.0) + 40.207).abs() < 1e-9);
        assert!(steady_thrust_n(&p, 1529.0) > 0.0);
        assert!(steady_thrust_n(&p, 1471.0) < 0.0);
    }

    #[test]
    fn curve_hits_the_16v_data_points() {
        let p = ThrusterParams::default();
        let kgf = 51.485 / 5.25;
        for [pwm, t] in KGF_FWD_16V {
            assert!((steady_thrust_n(&p, pwm) - t * kgf).abs() < 1e-9, "pwm {pwm}");
        }
        let kgf_rev = 40.207 / 4.07;
        for [pwm, t] in KGF_REV_16V {
            assert!((steady_thrust_n(&p, pwm) + t * kgf_rev).abs() < 1e-9, "pwm {pwm}");
        }
        // Strongly non-linear: a straight line from the dead band edge to the peak is off
        // by more than 10 % of the peak at 1728 us.
        let line = 51.485 * (1728.0 - 1528.0) / 372.0;
        assert!((line - steady_thrust_n(&p, 1728.0)).abs() / 51.485 > 0.1);
    }

    #[test]
    fn monotonic_and_continuous() {
        let p = ThrusterParams::default();
        let mut prev = steady_thrust_n(&p, 1100.0);
        let mut pwm = 1100.0;
        while pwm < 1900.0 {
            pwm += 0.25;
            let t = steady_thrust_n(&p, pwm);
            assert!(t >= prev, "not monotonic at {pwm}");
            assert!(t - prev < 0.1, "jump at {pwm}");
            prev = t;
        }
    }

    #[test]
    fn lag_reaches_63_percent_after_one_time_constant() {
        let p = ThrusterParams::default();
        let mut bank = ThrusterBank::default();
        let n = 100;
        for _ in 0..n {
            bank.step(&p, [1900; 4], p.lag_time_constant_s / n as f64);
        }
        let want = 51.485 * (1.0 - (-1.0f64).exp());
        assert!((bank.thrust_n[0] - want).abs() < 1e-9, "{} vs {want}", bank.thrust_n[0]);
        // One huge step lands on the steady value without overshoot.
        let mut b2 = ThrusterBank::default();
        b2.step(&p, [1100; 4], 100.0);
        assert!((b2.thrust_n[0] + 40.207).abs() < 1e-9);
    }

    #[test]
    fn rear_pair_equal_and_opposite_is_pure_positive_yaw() {
        let p = ThrusterParams::default();
        let bank = ThrusterBank { thrust_n: [10.0, -10.0, 0.0, 0.0] };
        let tau = bank.tau_body(&p);
        for (i, v) in tau.iter().enumerate().take(5) {
            assert!(v.abs() < 1e-12, "tau[{i}] = {v}");
        }
        assert!((tau[5] - 2.0 * 10.0 * 0.1435).abs() < 1e-12);
    }

    #[test]
    fn verticals_push_up_and_port_surplus_rolls_starboard_down() {
        let p = ThrusterParams::default();
        let up = ThrusterBank { thrust_n: [0.0, 0.0, 5.0, 5.0] }.tau_body(&p);
        assert!((up[2] + 10.0).abs() < 1e-12, "Z = {}", up[2]);
        assert!(up[3].abs() < 1e-12);
        let roll = ThrusterBank { thrust_n: [0.0, 0.0, 5.0, -5.0] }.tau_body(&p);
        assert!(roll[3] > 0.0 && roll[2].abs() < 1e-12);
        let surge = ThrusterBank { thrust_n: [5.0, 5.0, 0.0, 0.0] }.tau_body(&p);
        assert!((surge[0] - 10.0).abs() < 1e-12);
        // Thrust line 4 mm above the origin: forward thrust pitches the nose down (M < 0).
        assert!((surge[4] + 10.0 * 0.004).abs() < 1e-12);
    }

    #[test]
    fn bad_params_rejected() {
        let p = ThrusterParams { deadband_low_us: 1510.0, ..Default::default() };
        assert!(p.validate().is_err());
        let p = ThrusterParams {
            curve_forward: vec![[0.0, 0.0], [0.5, 0.6], [0.4, 0.7], [1.0, 1.0]],
            ..Default::default()
        };
        assert!(
            matches!(p.validate(), Err(ParamError::Invalid { ref field, .. }) if field == "thrusters.curve_forward")
        );
        let p = ThrusterParams {
            axes_frd: [[1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, -1.0]],
            ..Default::default()
        };
        assert!(p.validate().is_err());
    }
}

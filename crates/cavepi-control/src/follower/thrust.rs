//! The T200 thruster's steady thrust against its PWM and the inverse, for the allocation
//! (step 7 of the follower's design).

/// T200 steady thrust against the PWM distance from 1500 us, forward (N per us offset),
/// sampled from the twin's curve (`cavepi_sim::thruster`, near-dead-band exponent 2).
pub const T200_FORWARD_N: [[f64; 2]; 12] = [
    [28.0, 0.0],
    [32.0, 0.0148],
    [38.0, 0.0926],
    [46.0, 0.2999],
    [56.0, 0.7258],
    [70.0, 1.6330],
    [90.0, 3.5586],
    [124.0, 8.5318],
    [160.0, 13.1145],
    [228.0, 21.7708],
    [300.0, 34.5685],
    [400.0, 51.4850],
];

/// The same for reverse thrust (magnitudes), N.
pub const T200_REVERSE_N: [[f64; 2]; 12] = [
    [28.0, 0.0],
    [32.0, 0.0079],
    [38.0, 0.0496],
    [46.0, 0.1607],
    [56.0, 0.3887],
    [70.0, 0.8747],
    [90.0, 1.9061],
    [124.0, 4.5698],
    [160.0, 8.6398],
    [228.0, 17.8967],
    [300.0, 27.0171],
    [400.0, 40.2070],
];

/// Steady thrust of one T200 at `offset_us` from 1500 us ([`T200_FORWARD_N`], [`T200_REVERSE_N`]), N.
pub fn thrust_n(offset_us: f64) -> f64 {
    let interp = |t: &[[f64; 2]; 12], x: f64| -> f64 {
        if x <= t[0][0] {
            return 0.0;
        }
        for w in t.windows(2) {
            if x <= w[1][0] {
                return w[0][1] + (w[1][1] - w[0][1]) * (x - w[0][0]) / (w[1][0] - w[0][0]);
            }
        }
        t[11][1]
    };
    if offset_us >= 0.0 {
        interp(&T200_FORWARD_N, offset_us)
    } else {
        -interp(&T200_REVERSE_N, -offset_us)
    }
}

/// The inverse of [`thrust_n`]: the PWM offset from 1500 us for a thrust, us (0 for 0 N, the
/// dead-band edge for the smallest thrusts, saturated at the table's end).
pub fn pwm_offset_us(thrust_n: f64) -> f64 {
    let inv = |t: &[[f64; 2]; 12], f: f64| -> f64 {
        for w in t.windows(2) {
            if f <= w[1][1] {
                return w[0][0] + (w[1][0] - w[0][0]) * (f - w[0][1]) / (w[1][1] - w[0][1]).max(1e-12);
            }
        }
        t[11][0]
    };
    if thrust_n == 0.0 || thrust_n.is_nan() {
        0.0
    } else if thrust_n > 0.0 {
        inv(&T200_FORWARD_N, thrust_n)
    } else {
        -inv(&T200_REVERSE_N, -thrust_n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thrust_model_inverts() {
        for o in [30.0, 40.0, 55.0, 100.0, 250.0, 399.0, -33.0, -60.0, -300.0] {
            assert!((pwm_offset_us(thrust_n(o)) - o).abs() < 1e-9, "{o}");
        }
        assert_eq!(thrust_n(20.0), 0.0); // dead band
        assert_eq!(pwm_offset_us(0.0), 0.0);
        assert!((pwm_offset_us(1e-6) - 28.0).abs() < 0.01); // the smallest thrust: the band's edge
        assert_eq!(pwm_offset_us(100.0), 400.0); // saturated
    }
}

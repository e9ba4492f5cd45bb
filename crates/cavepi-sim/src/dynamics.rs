//! Fossen's 6-DOF equations of motion for CavePI, and a classical RK4 step.
//!
//! Notation (Fossen 2021, *Handbook of Marine Craft Hydrodynamics and Motion Control*,
//! 2nd ed.): `eta = [n, e, d, phi, theta, psi]` (NED position m, zyx Euler angles rad),
//! `nu = [u, v, w, p, q, r]` (FRD body velocities m/s, rad/s), `tau = [X, Y, Z, K, M, N]`
//! (body forces N and moments N m about the hull origin CO).
//!
//! Kinetics with an ocean current (Fossen 2021, Sec. 10.3; the 6-DOF model of Ch. 6, eq.
//! 6.1 with the relative velocity):
//!
//! ```text
//! M_RB nu_dot + C_RB(nu) nu + M_A nu_r_dot + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau
//! nu_r = nu - nu_c,   nu_c = [R(Theta)^T v_c; 0]   (irrotational current, constant in NED)
//! nu_c_dot = [-S(w) R^T v_c; 0]                     (since d/dt R^T = -S(w) R^T)
//! ```
//!
//! solved for `nu_dot` as `(M_RB + M_A) nu_dot = tau - C_RB nu - C_A nu_r - D nu_r - g
//! + M_A nu_c_dot`. Kinematics (Fossen 2021, Sec. 2.2, with `R` of eq. 2.18 and `T` of
//! eq. 2.29 from `cavepi_core::frames`):
//! `eta_dot = [R(Theta) nu_1; T(Theta) nu_2]`.
//!
//! # Known limitations (intentional)
//! Euler angles (singular at pitch +/-90 deg, which this pitch-stable vehicle never
//! reaches); no wave forces; the current is uniform and constant in NED; partial emergence
//! at the surface only scales the buoyant force (`buoyancy_scale`), leaving the centre of
//! buoyancy and the added mass unchanged; no contact forces (the runner adds those).

use crate::vehicle::{skew, ParamError, VehicleParams};
use cavepi_core::frames::{wrap_pi, Euler, Mat3, Vec3};
use nalgebra::{Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// The rigid body's state: pose in NED and velocity in the body frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RigidBodyState {
    /// `[n, e, d, phi, theta, psi]`: NED position (m) and zyx Euler angles (rad).
    pub eta: [f64; 6],
    /// `[u, v, w, p, q, r]`: FRD body linear (m/s) and angular (rad/s) velocity.
    pub nu: [f64; 6],
}

impl RigidBodyState {
    /// The attitude part of `eta`.
    pub fn euler(&self) -> Euler {
        Euler::new(self.eta[3], self.eta[4], self.eta[5])
    }
}

/// The vehicle model: parameters plus the precomputed mass matrices.
#[derive(Debug, Clone)]
pub struct Vehicle {
    params: VehicleParams,
    m_rb: Matrix6<f64>,
    m_a: Matrix6<f64>,
    m_inv: Matrix6<f64>,
    d_lin: [f64; 6],
    d_quad: [f64; 6],
}

/// `C(nu)` for a symmetric 6x6 mass matrix, in the velocity-dependent skew-symmetric
/// form of Fossen 2021, Sec. 3.3 (Theorem 3.2) for `C_RB`, and Sec. 6.3 for `C_A` (same
/// construction from `M_A`):
/// `C(nu) = [[0, -S(M11 nu1 + M12 nu2)], [-S(M11 nu1 + M12 nu2), -S(M21 nu1 + M22 nu2)]]`.
/// Skew-symmetric, so `nu^T C(nu) nu = 0`: these terms do no work.
fn coriolis(m: &Matrix6<f64>, nu: &Vector6<f64>) -> Matrix6<f64> {
    let nu1: Vector3<f64> = nu.fixed_rows::<3>(0).into();
    let nu2: Vector3<f64> = nu.fixed_rows::<3>(3).into();
    let sa = skew(&(m.fixed_view::<3, 3>(0, 0) * nu1 + m.fixed_view::<3, 3>(0, 3) * nu2));
    let sb = skew(&(m.fixed_view::<3, 3>(3, 0) * nu1 + m.fixed_view::<3, 3>(3, 3) * nu2));
    let mut c = Matrix6::zeros();
    c.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-sa));
    c.fixed_view_mut::<3, 3>(3, 0).copy_from(&(-sa));
    c.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-sb));
    c
}

/// `C_A(nu_r)`, optionally without the Munk-moment terms. Fossen's `remus100.py` zeroes
/// `C_A[4][0], C_A[0][4], C_A[4][2], C_A[2][4]` (pitch) and `C_A[5][0], C_A[0][5],
/// C_A[5][1], C_A[1][5]` (yaw) because they "can destabilize the model"; zeroing each
/// pair keeps `C_A` skew-symmetric, so no energy is created either way.
fn coriolis_added(m_a: &Matrix6<f64>, nu_r: &Vector6<f64>, munk: bool) -> Matrix6<f64> {
    let mut c = coriolis(m_a, nu_r);
    if !munk {
        for (i, j) in [(4, 0), (4, 2), (5, 0), (5, 1)] {
            c[(i, j)] = 0.0;
            c[(j, i)] = 0.0;
        }
    }
    c
}

fn add_scaled(a: &[f64; 6], b: &[f64; 6], k: f64) -> [f64; 6] {
    std::array::from_fn(|i| a[i] + k * b[i])
}

impl Vehicle {
    /// Validates the parameters and precomputes `M = M_RB + M_A` and its inverse.
    pub fn new(params: VehicleParams) -> Result<Vehicle, ParamError> {
        params.validate()?;
        let m_rb = params.m_rb();
        let m_a = params.m_a();
        let m_inv = (m_rb + m_a)
            .try_inverse()
            .ok_or_else(|| ParamError::NotPositiveDefinite { field: "mass matrix M_RB + M_A".into() })?;
        let d_lin = params.lin_damping();
        let d_quad = params.quad_damping();
        Ok(Vehicle { params, m_rb, m_a, m_inv, d_lin, d_quad })
    }

    /// The parameters this model was built from.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// The current in the body frame, `nu_c = [R^T v_c; 0]`.
    fn nu_current(euler: &Euler, current_ned_mps: [f64; 3]) -> Vector6<f64> {
        let vc_b = euler.rot_body_to_ned().transpose() * Vec3::from(current_ned_mps);
        Vector6::new(vc_b.x, vc_b.y, vc_b.z, 0.0, 0.0, 0.0)
    }

    /// Restoring forces `g(eta)` (Fossen 2021, eq. 4.6): weight `W` at `r_g` and buoyancy
    /// `B` (times `buoyancy_scale`) at `r_b`, written as
    /// `g = -[f_g + f_b; r_g x f_g + r_b x f_b]` with `f_g = R^T [0, 0, W]`,
    /// `f_b = -R^T [0, 0, B]`, which expands to eq. 4.6 term by term.
    pub fn restoring(&self, euler: &Euler, buoyancy_scale: f64) -> [f64; 6] {
        let p = &self.params;
        let rt: Mat3 = euler.rot_body_to_ned().transpose();
        let f_g = rt * Vec3::new(0.0, 0.0, p.weight_n());
        let f_b = rt * Vec3::new(0.0, 0.0, -p.buoyancy_n() * buoyancy_scale);
        let f = f_g + f_b;
        let m = Vec3::from(p.r_g_frd_m).cross(&f_g) + Vec3::from(p.r_b_frd_m).cross(&f_b);
        [-f.x, -f.y, -f.z, -m.x, -m.y, -m.z]
    }

    /// The state derivative `(eta_dot, nu_dot)` for body wrench `tau_body` (N, N m), a
    /// constant NED current (m/s) and a buoyancy scale in [0, 1] (1 = fully submerged).
    pub fn derivative(
        &self,
        s: &RigidBodyState,
        tau_body: &[f64; 6],
        current_ned_mps: [f64; 3],
        buoyancy_scale: f64,
    ) -> ([f64; 6], [f64; 6]) {
        let euler = s.euler();
        let r = euler.rot_body_to_ned();
        let t = euler.rates_body_to_euler();
        let nu = Vector6::from(s.nu);
        let nu_c = Self::nu_current(&euler, current_ned_mps);
        let nu_r = nu - nu_c;
        let w = Vector3::new(nu[3], nu[4], nu[5]);
        let vc_b = Vector3::new(nu_c[0], nu_c[1], nu_c[2]);
        // nu_c_dot = [-S(w) R^T v_c; 0] (Fossen 2021, Sec. 10.3).
        let vc_dot = -skew(&w) * vc_b;
        let nu_c_dot = Vector6::new(vc_dot.x, vc_dot.y, vc_dot.z, 0.0, 0.0, 0.0);

        // D(nu_r) nu_r: linear plus quadratic, diagonal (Fossen 2021, Sec. 6.4).
        let damp = Vector6::from_fn(|i, _| (self.d_lin[i] + self.d_quad[i] * nu_r[i].abs()) * nu_r[i]);
        let g = Vector6::from(self.restoring(&euler, buoyancy_scale.clamp(0.0, 1.0)));
        let rhs = Vector6::from(*tau_body)
            - coriolis(&self.m_rb, &nu) * nu
            - coriolis_added(&self.m_a, &nu_r, self.params.munk_moment) * nu_r
            - damp
            - g
            + self.m_a * nu_c_dot;
        let nu_dot = self.m_inv * rhs;

        // Kinematics, eta_dot = J(eta) nu (Fossen 2021, Sec. 2.2).
        let v1 = r * Vector3::new(nu[0], nu[1], nu[2]);
        let v2 = t * w;
        ([v1.x, v1.y, v1.z, v2.x, v2.y, v2.z], std::array::from_fn(|i| nu_dot[i]))
    }

    /// One classical RK4 step of `dt_s` with `tau_body`, the current and the buoyancy
    /// scale held constant over the step; yaw is wrapped to (-pi, pi] afterwards.
    pub fn step_rk4(
        &self,
        s: &RigidBodyState,
        tau_body: &[f64; 6],
        current_ned_mps: [f64; 3],
        buoyancy_scale: f64,
        dt_s: f64,
    ) -> RigidBodyState {
        let f = |x: &RigidBodyState| self.derivative(x, tau_body, current_ned_mps, buoyancy_scale);
        let at = |k: &([f64; 6], [f64; 6]), h: f64| RigidBodyState {
            eta: add_scaled(&s.eta, &k.0, h),
            nu: add_scaled(&s.nu, &k.1, h),
        };
        let k1 = f(s);
        let k2 = f(&at(&k1, 0.5 * dt_s));
        let k3 = f(&at(&k2, 0.5 * dt_s));
        let k4 = f(&at(&k3, dt_s));
        let comb = |a: &[f64; 6], b: &[f64; 6], c: &[f64; 6], d: &[f64; 6], x0: &[f64; 6]| -> [f64; 6] {
            std::array::from_fn(|i| x0[i] + dt_s / 6.0 * (a[i] + 2.0 * b[i] + 2.0 * c[i] + d[i]))
        };
        let mut out = RigidBodyState {
            eta: comb(&k1.0, &k2.0, &k3.0, &k4.0, &s.eta),
            nu: comb(&k1.1, &k2.1, &k3.1, &k4.1, &s.nu),
        };
        out.eta[5] = wrap_pi(out.eta[5]);
        out
    }

    /// Kinetic energy, J: `1/2 nu^T M_RB nu + 1/2 nu_r^T M_A nu_r` (the body's energy plus
    /// the fluid's, relative to the current). Equals `1/2 nu_r^T M nu_r` without current.
    pub fn kinetic_energy(&self, s: &RigidBodyState, current_ned_mps: [f64; 3]) -> f64 {
        let nu = Vector6::from(s.nu);
        let nu_r = nu - Self::nu_current(&s.euler(), current_ned_mps);
        0.5 * nu.dot(&(self.m_rb * nu)) + 0.5 * nu_r.dot(&(self.m_a * nu_r))
    }

    /// Potential energy of weight and buoyancy, J, zero with both centres at the NED
    /// origin: `U = -W z_g + B z_b` with `z_g = d + (R r_g)_z`, `z_b = d + (R r_b)_z`
    /// (NED z is down, so sinking lowers the weight's potential). `g(eta)` is its gradient.
    pub fn potential_energy(&self, s: &RigidBodyState, buoyancy_scale: f64) -> f64 {
        let p = &self.params;
        let r = s.euler().rot_body_to_ned();
        let z_g = s.eta[2] + (r * Vec3::from(p.r_g_frd_m)).z;
        let z_b = s.eta[2] + (r * Vec3::from(p.r_b_frd_m)).z;
        -p.weight_n() * z_g + p.buoyancy_n() * buoyancy_scale * z_b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.005;

    fn run(v: &Vehicle, s0: RigidBodyState, tau: [f64; 6], cur: [f64; 3], t_s: f64, dt: f64) -> RigidBodyState {
        let mut s = s0;
        for _ in 0..(t_s / dt).round() as usize {
            s = v.step_rk4(&s, &tau, cur, 1.0, dt);
        }
        s
    }

    /// Centre of mass straight below the centre of buoyancy: level is an equilibrium.
    fn level_trim() -> VehicleParams {
        VehicleParams { r_g_frd_m: [0.0, 0.0, 0.00455], r_b_frd_m: [0.0; 3], ..Default::default() }
    }

    fn neutral(mut p: VehicleParams) -> VehicleParams {
        p.displaced_volume_m3 = p.mass_kg / p.rho_water_kg_m3;
        p
    }

    /// Positive root of `q x^2 + l x = f`.
    fn terminal(q: f64, l: f64, f: f64) -> f64 {
        (-l + (l * l + 4.0 * q * f).sqrt()) / (2.0 * q)
    }

    #[test]
    fn restoring_matches_fossen_eq_4_6() {
        let v = Vehicle::new(VehicleParams { r_b_frd_m: [0.001, -0.002, -0.003], ..Default::default() }).unwrap();
        let p = v.params();
        let (w, b) = (p.weight_n(), p.buoyancy_n());
        let [xg, yg, zg] = p.r_g_frd_m;
        let [xb, yb, zb] = p.r_b_frd_m;
        let e = Euler::new(0.3, -0.2, 1.0);
        let (sf, cf) = e.roll_rad.sin_cos();
        let (st, ct) = e.pitch_rad.sin_cos();
        let want = [
            (w - b) * st,
            -(w - b) * ct * sf,
            -(w - b) * ct * cf,
            -(yg * w - yb * b) * ct * cf + (zg * w - zb * b) * ct * sf,
            (zg * w - zb * b) * st + (xg * w - xb * b) * ct * cf,
            -(xg * w - xb * b) * ct * sf - (yg * w - yb * b) * st,
        ];
        let got = v.restoring(&e, 1.0);
        for i in 0..6 {
            assert!((got[i] - want[i]).abs() < 1e-12, "g[{i}] {} vs {}", got[i], want[i]);
        }
    }

    #[test]
    fn buoyant_ascent_terminal_speed_matches_closed_form() {
        let v = Vehicle::new(level_trim()).unwrap();
        let p = v.params();
        let s = run(
            &v,
            RigidBodyState { eta: [0.0, 0.0, 5.0, 0.0, 0.0, 0.0], ..Default::default() },
            [0.0; 6],
            [0.0; 3],
            30.0,
            DT,
        );
        let want = terminal(p.quad_damping()[2], p.lin_damping()[2], p.buoyancy_n() - p.weight_n());
        assert!(s.nu[2] < 0.0, "must rise (w < 0 in FRD), w = {}", s.nu[2]);
        assert!((-s.nu[2] - want).abs() < 0.01 * want, "w {} vs closed form {want}", s.nu[2]);
        assert!(s.eta[3].abs() < 1e-9 && s.eta[4].abs() < 1e-9, "stays level");
        // About 0.12 m/s for the defaults (1.1 N net buoyancy).
        assert!((want - 0.1235).abs() < 0.002, "{want}");
    }

    #[test]
    fn surge_terminal_speed_matches_closed_form() {
        let v = Vehicle::new(neutral(level_trim())).unwrap();
        let p = v.params();
        let x = 4.0;
        let s = run(&v, RigidBodyState::default(), [x, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0; 3], 40.0, DT);
        let want = terminal(p.quad_damping()[0], p.lin_damping()[0], x);
        assert!((s.nu[0] - want).abs() < 0.01 * want, "u {} vs closed form {want}", s.nu[0]);
        assert!((s.nu[0] - want).abs() < 1e-4, "steady: u {} vs {want}", s.nu[0]);
    }

    #[test]
    fn no_energy_gain_with_thrusters_off() {
        for munk_moment in [false, true] {
            no_energy_gain(VehicleParams { munk_moment, ..neutral(VehicleParams::default()) });
        }
    }

    fn no_energy_gain(p: VehicleParams) {
        let v = Vehicle::new(p).unwrap();
        let mut s = RigidBodyState { eta: [1.0, -2.0, 3.0, 0.5, -0.3, 2.0], nu: [0.4, -0.3, 0.2, 0.8, -0.6, 1.1] };
        let energy = |s: &RigidBodyState| v.kinetic_energy(s, [0.0; 3]) + v.potential_energy(s, 1.0);
        let e0 = energy(&s);
        let mut prev = e0;
        for k in 0..(20.0 / DT) as usize {
            s = v.step_rk4(&s, &[0.0; 6], [0.0; 3], 1.0, DT);
            let e = energy(&s);
            assert!(e <= prev + 1e-9 * e0.abs(), "energy rose at step {k}: {prev} -> {e}");
            prev = e;
        }
        assert!(prev < e0 - 0.1, "damping must dissipate: {e0} -> {prev}");
    }

    #[test]
    fn rk4_5ms_matches_half_millisecond_run() {
        let v = Vehicle::new(VehicleParams::default()).unwrap();
        // A manoeuvre: surge, yaw, heave and roll wrenches switched every 2 s.
        let tau_at = |t: f64| -> [f64; 6] {
            match (t / 2.0) as usize {
                0 => [8.0, 0.0, -3.0, 0.0, -0.04, 0.0],
                1 => [8.0, 0.0, 0.0, 0.5, 0.0, 1.5],
                2 => [-4.0, 1.0, 3.0, -0.5, 0.0, -1.0],
                3 => [0.0, 0.0, -5.0, 0.0, 0.0, 2.0],
                _ => [6.0, 0.0, 2.0, 0.2, 0.0, -0.5],
            }
        };
        let cur = [0.1, -0.05, 0.0];
        let (mut a, mut b) = (RigidBodyState::default(), RigidBodyState::default());
        let sub = 10;
        for k in 0..(10.0 / DT) as usize {
            let tau = tau_at(k as f64 * DT);
            a = v.step_rk4(&a, &tau, cur, 1.0, DT);
            for _ in 0..sub {
                b = v.step_rk4(&b, &tau, cur, 1.0, DT / sub as f64);
            }
        }
        // Stated tolerance: 1e-6 m / rad / (m/s) / (rad/s) after 10 s.
        for i in 0..6 {
            let de = wrap_pi(a.eta[i] - b.eta[i]);
            assert!(de.abs() < 1e-6, "eta[{i}] differs by {de}");
            assert!((a.nu[i] - b.nu[i]).abs() < 1e-6, "nu[{i}] differs by {}", a.nu[i] - b.nu[i]);
        }
        assert!(a.eta[0] > 1.0, "the manoeuvre moves: {:?}", a.eta);
    }

    #[test]
    fn drifts_with_the_current() {
        let v = Vehicle::new(neutral(level_trim())).unwrap();
        let cur = [0.12, 0.16, 0.0];
        let s = run(
            &v,
            RigidBodyState { eta: [0.0, 0.0, 2.0, 0.0, 0.0, 0.3], ..Default::default() },
            [0.0; 6],
            cur,
            60.0,
            DT,
        );
        let nu_r = Vector6::from(s.nu) - Vehicle::nu_current(&s.euler(), cur);
        assert!(nu_r.norm() < 2e-3, "relative velocity {nu_r:?}");
        let v_ned = s.euler().rot_body_to_ned() * Vec3::new(s.nu[0], s.nu[1], s.nu[2]);
        assert!((v_ned - Vec3::from(cur)).norm() < 2e-3, "{v_ned:?}");
        assert!(s.eta[0] > 3.0 && s.eta[1] > 4.0, "carried downstream: {:?}", s.eta);
    }

    #[test]
    fn roll_and_pitch_restore_towards_the_trim() {
        // Neutral buoyancy: a rising vehicle's damping would bias the pitch trim.
        // With the centre of buoyancy at the hull origin the 0.8 mm aft centre of mass trims
        // the nose up by atan(0.8 / 4.55) = 10 deg; the default ballasting trims level.
        for (rb_x, trim_deg) in [(0.0, 10.0f64), (-0.0008, 0.0)] {
            let mut p = neutral(VehicleParams::default());
            p.r_b_frd_m[0] = rb_x;
            let v = Vehicle::new(p).unwrap();
            let s0 = RigidBodyState { eta: [0.0, 0.0, 3.0, 20f64.to_radians(), 0.0, 0.0], ..Default::default() };
            let mut s = s0;
            let mut max_after_first_swing: f64 = 0.0;
            for k in 0..(20.0 / DT) as usize {
                s = v.step_rk4(&s, &[0.0; 6], [0.0; 3], 1.0, DT);
                if k as f64 * DT > 2.0 {
                    max_after_first_swing = max_after_first_swing.max(s.eta[3].abs());
                }
            }
            assert!(max_after_first_swing < 10f64.to_radians(), "{max_after_first_swing}");
            assert!(s.eta[3].abs() < 1f64.to_radians(), "roll {}", s.eta[3].to_degrees());
            let trim = (rb_x + 0.0008f64).atan2(0.00455); // (x_b - x_g) / BG
            assert!((trim.to_degrees() - trim_deg).abs() < 0.1);
            assert!((s.eta[4] - trim).abs() < 1f64.to_radians(), "pitch {}", s.eta[4].to_degrees());
        }
    }

    #[test]
    fn zero_buoyancy_scale_sinks() {
        let v = Vehicle::new(level_trim()).unwrap();
        let s0 = RigidBodyState::default();
        let (_, nu_dot) = v.derivative(&s0, &[0.0; 6], [0.0; 3], 0.0);
        let p = v.params();
        // At rest the heave acceleration is W / (m + Z_wdot) (the mass matrix couples
        // heave with nothing when r_g lies on the z axis).
        let want = p.weight_n() / (p.mass_kg + p.added_mass_kg[2]);
        assert!((nu_dot[2] - want).abs() < 1e-9, "{} vs {want}", nu_dot[2]);
    }
}

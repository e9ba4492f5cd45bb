//! The vehicle's physical parameters: mass, inertia, hydrostatics, added mass, damping,
//! hull geometry for contact, and the thrusters.
//!
//! # Frames and the conversion from the authors' digital twin
//!
//! Everything here is in the body frame FRD (x forward, y starboard, z down), origin at
//! the hull's geometric centre. The authors' Gazebo twin uses FLU (x forward, y port,
//! z up); a point `(x, y, z)_FLU` is `(x, -y, -z)_FRD`, and an inertia tensor transforms
//! as `S I S` with `S = diag(1, -1, -1)`, so the tensor elements `xy` and `xz` change
//! sign and `yz` does not.
//!
//! * Centre of mass `(-0.8 mm, 0, -4.55 mm)_FLU` (facts section 1) is 4.55 mm *below*
//!   the origin: `r_g = (-0.0008, 0, +0.00455)` m FRD.
//! * Centre of buoyancy: the facts give none; it is put at the hull origin, 4.55 mm above
//!   the centre of mass, so the vehicle is statically stable in roll and pitch.
//!   Consequence (intentional, it is what the twin's numbers say): the 0.8 mm aft offset
//!   of the centre of mass trims the vehicle about `atan(0.8 / 4.55)` = 10 deg nose-up at
//!   rest.
//! * Inertia: the twin's tensor element `ixz = -0.00107` kg m^2 (FLU) becomes the FRD
//!   tensor element `+0.00107` (the product of inertia `integral(x z dm)` is then
//!   `-0.00107` in FRD). The facts call the tensor "about the body origin"; it is used as
//!   `I_o` in `M_RB` (Fossen 2021, Sec. 3.3). Had it been about the centre of mass, the
//!   difference `m S(r_g)^2` is below 1.8e-4 kg m^2 (< 0.5 % of `Ixx`).
//!
//! # Added mass (ESTIMATES, not measured)
//!
//! Hull: acrylic cylinder of radius `a = 0.08255` m (6.5 in OD) and length `L = 0.298` m.
//! * Sway and heave, strip theory (a 2-D circle has added mass `rho pi a^2` per unit
//!   length): `Y_vdot = rho pi a^2 L = 6.39 kg`. Heave adds the two vertical thruster ducts
//!   as discs of radius `r_d = 0.05` m (`(8/3) rho r_d^3` = 0.333 kg each):
//!   `Z_wdot = 6.39 + 0.67 = 7.05 kg`.
//! * Surge: Lamb's k-factor of the prolate spheroid with the hull's length/diameter ratio
//!   1.8 (Lamb 1932, as Fossen's `remus100.py` uses it): `k1 = alpha0 / (2 - alpha0)`
//!   = 0.241 with `alpha0 = 2 (1 - e^2) / e^3 (ln((1 + e) / (1 - e)) / 2 - e)`, times the
//!   displaced mass 8.714 kg: `X_udot = 2.10 kg`. Higher than the "few per cent" of a
//!   slender torpedo because this hull is short and blunt.
//! * Pitch and yaw, strip theory: `M_qdot = N_rdot = rho pi a^2 L^3 / 12 = 0.0473 kg m^2`.
//! * Roll: a circular section has none; the vertical thruster ducts at `y = +/-0.1435` m
//!   give `K_pdot = 2 (8/3) rho r_d^3 y^2 = 0.0137 kg m^2`.
//!
//! The open frame (0.38 m wide) is ignored beyond that; the true heave and roll terms are
//! probably larger. The test `added_mass_defaults_follow_the_formulas` recomputes them.
//!
//! # Damping
//!
//! * Quadratic, from the twin (facts section 1): `F_i = -1/2 rho Cd A_i v_i |v_i|`,
//!   `Cd = 1.2`, `A = (0.053, 0.065, 0.087)` m^2.
//! * Rotational quadratic: the twin applies the same formula to the angular rate with
//!   `Cd x (0.05, 0.1, 0.1)` and the same areas. Here that becomes a moment
//!   `M_i = -1/2 rho (Cd f_i) A_i l_i^3 w_i |w_i|` with a characteristic lever arm `l_i`
//!   (a force at `l` from the axis moving at `w l`). FUDGE FACTOR: the default
//!   `l = 1 m` reproduces the twin literally (its formula ignores the units); a physical
//!   lever arm of ~0.19 m would give about 150 times less yaw drag.
//! * Linear: FUDGE FACTOR, not from the twin. Fossen recommends a linear term so that
//!   motion decays at low speed; chosen so the linear term equals the quadratic one at
//!   0.05 m/s (0.05 rad/s for rotation): `D_lin_i = 0.05 * D_quad_i`.
//!
//! # Known limitations (intentional)
//! Diagonal added mass and damping (no cross terms), no lift, no thruster-hull
//! interaction, constant density.

use crate::thruster::ThrusterParams;
use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};

/// A parameter outside its physical range, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// Not a finite number.
    #[error("parameter `{field}` is not finite")]
    NotFinite {
        /// The offending field.
        field: String,
    },
    /// Must be strictly positive.
    #[error("parameter `{field}` = {value} must be > 0")]
    NotPositive {
        /// The offending field.
        field: String,
        /// Its value.
        value: f64,
    },
    /// Must be zero or positive.
    #[error("parameter `{field}` = {value} must be >= 0")]
    Negative {
        /// The offending field.
        field: String,
        /// Its value.
        value: f64,
    },
    /// A matrix that must be symmetric positive definite is not.
    #[error("parameter `{field}` is not positive definite")]
    NotPositiveDefinite {
        /// The offending field.
        field: String,
    },
    /// Any other inconsistency.
    #[error("parameter `{field}`: {reason}")]
    Invalid {
        /// The offending field.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

pub(crate) fn check_finite(field: &str, v: f64) -> Result<(), ParamError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ParamError::NotFinite { field: field.to_string() })
    }
}

pub(crate) fn check_positive(field: &str, v: f64) -> Result<(), ParamError> {
    check_finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(ParamError::NotPositive { field: field.to_string(), value: v })
    }
}

pub(crate) fn check_non_negative(field: &str, v: f64) -> Result<(), ParamError> {
    check_finite(field, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(ParamError::Negative { field: field.to_string(), value: v })
    }
}

/// The vehicle's physical parameters (FRD body frame, SI units). Defaults are the
/// facts' values (sections 1 and 8) converted from the twin's FLU frame; see the module
/// docs for every conversion and estimate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleParams {
    /// Dry mass, kg. Default 8.6 (facts section 1; one figure says 8.8).
    pub mass_kg: f64,
    /// Displaced volume, m^3. Default 8.714e-3 (twin): B = 85.5 N vs W = 84.4 N.
    pub displaced_volume_m3: f64,
    /// Water density, kg/m^3. Default 1000 (fresh water, as the twin).
    pub rho_water_kg_m3: f64,
    /// Gravitational acceleration, m/s^2. Default 9.81.
    pub gravity_mps2: f64,
    /// Inertia tensor element xx about the origin (FRD), kg m^2. Default 0.04176 (twin).
    pub ixx_kg_m2: f64,
    /// Inertia tensor element yy, kg m^2. Default 0.09939 (twin).
    pub iyy_kg_m2: f64,
    /// Inertia tensor element zz, kg m^2. Default 0.10141 (twin).
    pub izz_kg_m2: f64,
    /// Inertia tensor element xy (FRD; = minus the product of inertia), kg m^2. Default 0.
    pub ixy_kg_m2: f64,
    /// Inertia tensor element xz (FRD), kg m^2. Default +0.00107: the twin's FLU element
    /// -0.00107 with its sign flipped by the FLU -> FRD conversion.
    pub ixz_kg_m2: f64,
    /// Inertia tensor element yz (FRD), kg m^2. Default 0.
    pub iyz_kg_m2: f64,
    /// Centre of mass from the origin, FRD, m. Default (-0.0008, 0, 0.00455).
    pub r_g_frd_m: [f64; 3],
    /// Centre of buoyancy from the origin, FRD, m. Default (0, 0, 0) (assumed).
    pub r_b_frd_m: [f64; 3],
    /// Added mass in surge, sway, heave (`-X_udot, -Y_vdot, -Z_wdot` as positive
    /// numbers), kg. Default (2.10, 6.39, 7.05): ESTIMATES, see the module docs.
    pub added_mass_kg: [f64; 3],
    /// Added inertia in roll, pitch, yaw (`-K_pdot, -M_qdot, -N_rdot`), kg m^2.
    /// Default (0.0137, 0.0473, 0.0473): ESTIMATES, see the module docs.
    pub added_inertia_kg_m2: [f64; 3],
    /// Linear damping in surge, sway, heave, N s/m. FUDGE FACTOR. Default
    /// (1.59, 1.95, 2.61) = 0.05 m/s times the quadratic coefficients.
    pub lin_damping_n_s_per_m: [f64; 3],
    /// Linear damping in roll, pitch, yaw, N m s/rad. FUDGE FACTOR. Default
    /// (0.0795, 0.195, 0.261) = 0.05 rad/s times the rotational quadratic coefficients.
    pub lin_damping_n_m_s_per_rad: [f64; 3],
    /// Drag coefficient of the twin's quadratic drag, dimensionless. Default 1.2.
    pub drag_cd: f64,
    /// Projected areas along x, y, z, m^2. Default (0.053, 0.065, 0.087) (twin).
    pub drag_area_m2: [f64; 3],
    /// Rotational drag multiplies `drag_cd` by these for roll, pitch, yaw, dimensionless.
    /// Default (0.05, 0.1, 0.1) (twin).
    pub rot_drag_cd_factor: [f64; 3],
    /// Characteristic lever arm turning the rotational drag into a moment, m.
    /// FUDGE FACTOR. Default (1, 1, 1), which reproduces the twin's formula literally.
    pub rot_drag_lever_m: [f64; 3],
    /// Keep the Munk-moment terms of `C_A(nu_r)` (pitch and yaw moments from combined
    /// surge-heave and surge-sway flow). Default false, as Fossen's `remus100.py`: with
    /// `Z_wdot - X_udot` = 4.95 kg against a hydrostatic pitch stiffness of only
    /// `W BG_z` = 0.38 N m/rad, the potential-flow Munk moment makes the unactuated pitch
    /// diverge above about 0.28 m/s, while the real vehicle cruises; flow separation on
    /// this bluff open frame is expected to weaken it. FLAGGED modelling choice.
    pub munk_moment: bool,
    /// Hull tube radius, m (contact geometry). Default 0.08255 (6.5 in OD).
    pub hull_radius_m: f64,
    /// Hull tube length, m (contact geometry). Default 0.298.
    pub hull_length_m: f64,
    /// Half of the maximum width (frame and thrusters), m. Default 0.19 (0.38 m wide).
    pub half_width_m: f64,
    /// The thrusters.
    pub thrusters: ThrusterParams,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            mass_kg: 8.6,
            displaced_volume_m3: 8.714e-3,
            rho_water_kg_m3: 1000.0,
            gravity_mps2: 9.81,
            ixx_kg_m2: 0.04176,
            iyy_kg_m2: 0.09939,
            izz_kg_m2: 0.10141,
            ixy_kg_m2: 0.0,
            ixz_kg_m2: 0.00107,
            iyz_kg_m2: 0.0,
            r_g_frd_m: [-0.0008, 0.0, 0.00455],
            // centre of buoyancy straight above the centre of mass: the vehicle is ballasted to
            // trim level (with it at the hull origin the 0.8 mm aft CG would pitch it 10 deg up)
            r_b_frd_m: [-0.0008, 0.0, 0.0],
            added_mass_kg: [2.10, 6.39, 7.05],
            added_inertia_kg_m2: [0.0137, 0.0473, 0.0473],
            lin_damping_n_s_per_m: [1.59, 1.95, 2.61],
            lin_damping_n_m_s_per_rad: [0.0795, 0.195, 0.261],
            drag_cd: 1.2,
            drag_area_m2: [0.053, 0.065, 0.087],
            rot_drag_cd_factor: [0.05, 0.1, 0.1],
            rot_drag_lever_m: [1.0, 1.0, 1.0],
            munk_moment: false,
            hull_radius_m: 0.08255,
            hull_length_m: 0.298,
            half_width_m: 0.19,
            thrusters: ThrusterParams::default(),
        }
    }
}

/// `S(v)`: the skew-symmetric cross-product matrix, `S(a) b = a x b` (Fossen 2021, Sec. 2.1).
pub(crate) fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn is_spd(m: &Matrix6<f64>) -> bool {
    (m - m.transpose()).norm() <= 1e-12 * m.norm() && m.cholesky().is_some()
}

impl VehicleParams {
    /// Weight `W = m g`, N.
    pub fn weight_n(&self) -> f64 {
        self.mass_kg * self.gravity_mps2
    }

    /// Buoyancy `B = rho g V`, N.
    pub fn buoyancy_n(&self) -> f64 {
        self.rho_water_kg_m3 * self.gravity_mps2 * self.displaced_volume_m3
    }

    /// The inertia tensor about the origin, FRD, kg m^2.
    pub fn inertia_origin_kg_m2(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.ixx_kg_m2,
            self.ixy_kg_m2,
            self.ixz_kg_m2,
            self.ixy_kg_m2,
            self.iyy_kg_m2,
            self.iyz_kg_m2,
            self.ixz_kg_m2,
            self.iyz_kg_m2,
            self.izz_kg_m2,
        )
    }

    /// Rigid-body mass matrix about the origin CO (Fossen 2021, Sec. 3.3):
    /// `M_RB = [[m I, -m S(r_g)], [m S(r_g), I_o]]`.
    pub fn m_rb(&self) -> Matrix6<f64> {
        let m = self.mass_kg;
        let s = skew(&Vector3::from(self.r_g_frd_m)) * m;
        let mut out = Matrix6::zeros();
        out.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * m));
        out.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-s));
        out.fixed_view_mut::<3, 3>(3, 0).copy_from(&s);
        out.fixed_view_mut::<3, 3>(3, 3).copy_from(&self.inertia_origin_kg_m2());
        out
    }

    /// Added-mass matrix `M_A = diag(-X_udot, ..., -N_rdot)` (Fossen 2021, Sec. 6.3;
    /// diagonal for a body with three planes of symmetry).
    pub fn m_a(&self) -> Matrix6<f64> {
        let a = self.added_mass_kg;
        let j = self.added_inertia_kg_m2;
        Matrix6::from_diagonal(&nalgebra::Vector6::new(a[0], a[1], a[2], j[0], j[1], j[2]))
    }

    /// Quadratic damping coefficients `d_i` in `D_quad,i = d_i |nu_i|`: N s^2/m^2 for
    /// surge, sway, heave, N m s^2/rad^2 for roll, pitch, yaw.
    pub fn quad_damping(&self) -> [f64; 6] {
        let q = 0.5 * self.rho_water_kg_m3 * self.drag_cd;
        let a = self.drag_area_m2;
        let f = self.rot_drag_cd_factor;
        let l = self.rot_drag_lever_m;
        [
            q * a[0],
            q * a[1],
            q * a[2],
            q * f[0] * a[0] * l[0].powi(3),
            q * f[1] * a[1] * l[1].powi(3),
            q * f[2] * a[2] * l[2].powi(3),
        ]
    }

    /// Linear damping coefficients, SI (N s/m, N m s/rad).
    pub fn lin_damping(&self) -> [f64; 6] {
        let t = self.lin_damping_n_s_per_m;
        let r = self.lin_damping_n_m_s_per_rad;
        [t[0], t[1], t[2], r[0], r[1], r[2]]
    }

    /// Rejects non-physical values, naming the field.
    pub fn validate(&self) -> Result<(), ParamError> {
        check_positive("mass_kg", self.mass_kg)?;
        check_positive("displaced_volume_m3", self.displaced_volume_m3)?;
        check_positive("rho_water_kg_m3", self.rho_water_kg_m3)?;
        check_positive("gravity_mps2", self.gravity_mps2)?;
        for (name, v) in [("ixx_kg_m2", self.ixx_kg_m2), ("iyy_kg_m2", self.iyy_kg_m2), ("izz_kg_m2", self.izz_kg_m2)] {
            check_positive(name, v)?;
        }
        for (name, v) in [("ixy_kg_m2", self.ixy_kg_m2), ("ixz_kg_m2", self.ixz_kg_m2), ("iyz_kg_m2", self.iyz_kg_m2)] {
            check_finite(name, v)?;
        }
        for i in 0..3 {
            check_finite("r_g_frd_m", self.r_g_frd_m[i])?;
            check_finite("r_b_frd_m", self.r_b_frd_m[i])?;
            check_non_negative("added_mass_kg", self.added_mass_kg[i])?;
            check_non_negative("added_inertia_kg_m2", self.added_inertia_kg_m2[i])?;
            check_non_negative("lin_damping_n_s_per_m", self.lin_damping_n_s_per_m[i])?;
            check_non_negative("lin_damping_n_m_s_per_rad", self.lin_damping_n_m_s_per_rad[i])?;
            check_non_negative("drag_area_m2", self.drag_area_m2[i])?;
            check_non_negative("rot_drag_cd_factor", self.rot_drag_cd_factor[i])?;
            check_non_negative("rot_drag_lever_m", self.rot_drag_lever_m[i])?;
        }
        check_non_negative("drag_cd", self.drag_cd)?;
        check_positive("hull_radius_m", self.hull_radius_m)?;
        check_positive("hull_length_m", self.hull_length_m)?;
        check_positive("half_width_m", self.half_width_m)?;
        if self.half_width_m < self.hull_radius_m {
            return Err(ParamError::Invalid {
                field: "half_width_m".into(),
                reason: format!("{} m is narrower than the hull radius", self.half_width_m),
            });
        }
        let i_o = self.inertia_origin_kg_m2();
        if i_o.cholesky().is_none() {
            return Err(ParamError::NotPositiveDefinite { field: "inertia (ixx_kg_m2..iyz_kg_m2)".into() });
        }
        // The inertia about the centre of mass must also be positive definite: it is the
        // Schur complement of `m I` in `M_RB`, so this is `M_RB` being positive definite.
        if !is_spd(&self.m_rb()) {
            return Err(ParamError::NotPositiveDefinite {
                field: "inertia about the centre of mass (inertia with r_g_frd_m)".into(),
            });
        }
        self.thrusters.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn defaults_are_valid_and_slightly_buoyant() {
        let p = VehicleParams::default();
        p.validate().unwrap();
        let net = p.buoyancy_n() - p.weight_n();
        assert!((net - 1.118).abs() < 0.01, "net buoyancy {net}");
        // Centre of mass below the centre of buoyancy: statically stable.
        assert!(p.r_g_frd_m[2] > p.r_b_frd_m[2]);
    }

    #[test]
    fn added_mass_defaults_follow_the_formulas() {
        let p = VehicleParams::default();
        let (rho, a, l) = (p.rho_water_kg_m3, p.hull_radius_m, p.hull_length_m);
        let strip = rho * PI * a * a * l;
        let disc = 8.0 / 3.0 * rho * 0.05f64.powi(3);
        // Lamb's k1 for a prolate spheroid of the hull's L/D.
        let b_over_a = 2.0 * a / l;
        let e = (1.0 - b_over_a * b_over_a).sqrt();
        let alpha0 = 2.0 * (1.0 - e * e) / e.powi(3) * (0.5 * ((1.0 + e) / (1.0 - e)).ln() - e);
        let k1 = alpha0 / (2.0 - alpha0);
        let rel = |x: f64, y: f64| (x - y).abs() / y;
        assert!(rel(p.added_mass_kg[0], k1 * rho * p.displaced_volume_m3) < 0.01);
        assert!(rel(p.added_mass_kg[1], strip) < 0.01);
        assert!(rel(p.added_mass_kg[2], strip + 2.0 * disc) < 0.01);
        assert!(rel(p.added_inertia_kg_m2[0], 2.0 * disc * 0.1435f64.powi(2)) < 0.01);
        assert!(rel(p.added_inertia_kg_m2[1], strip * l * l / 12.0) < 0.01);
        assert!(rel(p.added_inertia_kg_m2[2], strip * l * l / 12.0) < 0.01);
        // Linear damping: 0.05 m/s (rad/s) crossover with the quadratic term.
        let q = p.quad_damping();
        let lin = p.lin_damping();
        for i in 0..6 {
            assert!(rel(lin[i], 0.05 * q[i]) < 0.01, "axis {i}: {} vs {}", lin[i], 0.05 * q[i]);
        }
    }

    #[test]
    fn validate_names_the_field() {
        let mut p = VehicleParams { mass_kg: 0.0, ..Default::default() };
        assert!(matches!(p.validate(), Err(ParamError::NotPositive { ref field, .. }) if field == "mass_kg"));
        p = VehicleParams { drag_area_m2: [0.05, -0.1, 0.08], ..Default::default() };
        assert!(matches!(p.validate(), Err(ParamError::Negative { ref field, .. }) if field == "drag_area_m2"));
        p = VehicleParams { ixz_kg_m2: 0.2, ..Default::default() };
        assert!(matches!(p.validate(), Err(ParamError::NotPositiveDefinite { .. })));
        p = VehicleParams { lin_damping_n_m_s_per_rad: [0.0, f64::NAN, 0.0], ..Default::default() };
        assert!(matches!(p.validate(), Err(ParamError::NotFinite { .. })));
    }

    #[test]
    fn toml_round_trip_and_unknown_fields_rejected() {
        let p = VehicleParams::default();
        let s = toml::to_string(&p).unwrap();
        let back: VehicleParams = toml::from_str(&s).unwrap();
        assert_eq!(back, p);
        let partial: VehicleParams = toml::from_str("mass_kg = 8.8").unwrap();
        assert_eq!(partial.mass_kg, 8.8);
        assert_eq!(partial.drag_cd, 1.2);
        assert!(toml::from_str::<VehicleParams>("mass = 8.8").is_err());
    }
}

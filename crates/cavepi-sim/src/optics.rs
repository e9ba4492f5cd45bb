//! Physically based underwater image formation for the twin's cameras (opt-in).
//!
//! A world with an `[optics]` table (or a caller of [`crate::render::render_physical`]) gets
//! this model instead of the simple shading; without one every frame is what it always was.
//! Per colour channel `c`, for a primary ray that hits a surface of albedo `rho` at range `r`
//! (docs/rendering.md has the derivation and the sources):
//!
//! ```text
//! L_c = rho_c E_c(p) exp(-beta_D,c r)                      direct signal (Akkaynak-Treibitz 2018)
//!     + B_inf,c A_c (1 - exp(-beta_B,c r))                 ambient backscatter (veiling light)
//!     + S_c(r)                                             spotlight backscatter (Jaffe-McGlamery)
//! E_c(p) = E_0 exp(-K_d,c z_p) (1 + n.up)/2                daylight fading with depth z
//!        + sum_j I_j P_j(angle) max(0, n.l) exp(-beta_D,c d_j) / d_j^2    the two lights
//! A_c = E_0 exp(-K_d,c z_cam)
//! S_c(r) = int_0^r beta_B,c / (4 pi) sum_j I_j P_j exp(-beta_D,c (d_j(t) + t)) / d_j(t)^2 dt
//! ```
//!
//! then marine snow (particles lit by the same light), vignetting, exposure and gain, shot
//! noise (Gaussian with variance equal to the electron count, the Poisson limit) and read
//! noise, and quantisation. With zero attenuation and backscatter, no lights and unit
//! daylight on a flat floor the pixel is `255 gain exposure rho`: plain Lambert shading.

use cavepi_core::frames::{Mat3, Vec3};
use serde::{Deserialize, Serialize};

/// A spotlight as written in `[[optics.lights]]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spotlight {
    /// Where the light sits on the vehicle, body FRD, m.
    pub pos_body_m: [f64; 3],
    /// Where it points, body FRD (any length; normalised).
    pub dir_body: [f64; 3],
    /// Half-angle of the cone, deg (light beyond it is zero).
    #[serde(default = "default_half_angle")]
    pub half_angle_deg: f64,
    /// Falloff exponent inside the cone: intensity ~ cos(angle off axis)^falloff.
    #[serde(default = "default_falloff")]
    pub falloff_exp: f64,
    /// Radiant intensity on the axis, in units where daylight at the surface is 1 (an
    /// intensity of 1 gives irradiance 1 at 1 m in clear water).
    #[serde(default = "default_intensity")]
    pub intensity: f64,
}

fn default_half_angle() -> f64 {
    60.0
}
fn default_falloff() -> f64 {
    3.0
}
fn default_intensity() -> f64 {
    0.5
}

/// CavePI's two lights (the paper gives no mounting; assumed: either side of the nose,
/// under the hull, pointing straight down, with the wide beam of a dive light such as Blue
/// Robotics' Lumen, about 135 deg across in air).
pub fn default_lights() -> Vec<Spotlight> {
    let light = |e: f64| Spotlight {
        pos_body_m: [0.12, e, 0.05],
        dir_body: [0.0, 0.0, 1.0],
        half_angle_deg: 60.0,
        falloff_exp: 3.0,
        intensity: 0.5,
    };
    vec![light(-0.15), light(0.15)]
}

/// `[optics]` in a world file: a water preset and per-field overrides. Every field is
/// optional; what is absent comes from the preset (`water`, default `tank`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpticsSpec {
    /// Water preset: one of [`PRESETS`] (`clear-spring`, `tank`, `coastal`, `silty-cave`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub water: Option<String>,
    /// Attenuation coefficient of the direct signal per channel (R, G, B), 1/m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beta_d_per_m: Option<[f64; 3]>,
    /// Backscatter coefficient per channel, 1/m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub beta_b_per_m: Option<[f64; 3]>,
    /// Veiling light (backscatter at infinite range under unit daylight), RGB 0..1.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub b_inf_rgb: Option<[f64; 3]>,
    /// Diffuse attenuation of daylight with depth per channel, 1/m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kd_per_m: Option<[f64; 3]>,
    /// Daylight irradiance just under the surface (1 = full scale at unit exposure; 0 = a cave).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub daylight: Option<f64>,
    /// Whether the vehicle's lights are on.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lights_on: Option<bool>,
    /// The vehicle's lights (default: CavePI's two, [`default_lights`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lights: Option<Vec<Spotlight>>,
    /// Exposure, relative (1 = nominal).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub exposure: Option<f64>,
    /// Analogue gain, relative (1 = nominal; noise grows with it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    /// Electrons at full scale at unit gain (shot noise: sd = sqrt(electrons)).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub full_well_e: Option<f64>,
    /// Read noise, electrons (1 sigma).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub read_noise_e: Option<f64>,
    /// Vignetting strength 0..1: the image is scaled by 1 - v + v cos^4(angle off axis).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vignetting: Option<f64>,
    /// Exposure time, s (motion blur when a velocity is given).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub exposure_time_s: Option<f64>,
    /// Sub-frames averaged for motion blur (1 = none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub blur_subframes: Option<u32>,
    /// Marine snow: particles per cubic metre.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub snow_per_m3: Option<f64>,
    /// Marine snow particle radius, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub snow_radius_m: Option<f64>,
    /// Whether the rope, strands and markers cast the lights' shadows (default true).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shadows: Option<bool>,
    /// Radial lens distortion `[k1, k2]` (Brown), on normalised image coordinates (default none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub distortion_k: Option<[f64; 2]>,
}

/// The resolved model: every parameter set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Optics {
    /// The preset it started from.
    pub water: String,
    /// Direct-signal attenuation, 1/m per channel.
    pub beta_d_per_m: [f64; 3],
    /// Backscatter coefficient, 1/m per channel.
    pub beta_b_per_m: [f64; 3],
    /// Veiling light under unit daylight, RGB 0..1.
    pub b_inf_rgb: [f64; 3],
    /// Daylight attenuation with depth, 1/m per channel.
    pub kd_per_m: [f64; 3],
    /// Daylight just under the surface.
    pub daylight: f64,
    /// Whether the lights are on.
    pub lights_on: bool,
    /// The lights.
    pub lights: Vec<Spotlight>,
    /// Exposure, relative.
    pub exposure: f64,
    /// Gain, relative.
    pub gain: f64,
    /// Full-well electrons at unit gain.
    pub full_well_e: f64,
    /// Read noise, electrons.
    pub read_noise_e: f64,
    /// Vignetting strength 0..1.
    pub vignetting: f64,
    /// Exposure time, s.
    pub exposure_time_s: f64,
    /// Motion-blur sub-frames.
    pub blur_subframes: u32,
    /// Marine snow density, 1/m^3.
    pub snow_per_m3: f64,
    /// Marine snow radius, m.
    pub snow_radius_m: f64,
    /// Shadows of the rope, strands and markers in the lights (shadow maps, docs/rendering.md).
    #[serde(default = "default_shadows")]
    pub shadows: bool,
    /// Radial lens distortion `[k1, k2]`: a ray at normalised pinhole coordinates x_u lands
    /// at x_d = x_u (1 + k1 r^2 + k2 r^4), r = |x_u| (k1 < 0: barrel). `[0, 0]`: a pinhole.
    #[serde(default)]
    pub distortion_k: [f64; 2],
}

fn default_shadows() -> bool {
    true
}

/// A water preset: name, one line, and its model.
pub struct Preset {
    /// Name as written in `water = "..."`.
    pub name: &'static str,
    /// What it stands for.
    pub what: &'static str,
    /// The parameters.
    pub optics: fn() -> Optics,
}

fn base(water: &str, beta_d: [f64; 3], beta_b: [f64; 3], b_inf: [f64; 3], kd: [f64; 3], daylight: f64) -> Optics {
    Optics {
        water: water.to_string(),
        beta_d_per_m: beta_d,
        beta_b_per_m: beta_b,
        b_inf_rgb: b_inf,
        kd_per_m: kd,
        daylight,
        lights_on: true,
        lights: default_lights(),
        exposure: 1.0,
        gain: 1.0,
        full_well_e: 10_000.0,
        read_noise_e: 5.0,
        vignetting: 0.5,
        exposure_time_s: 1.0 / 60.0,
        blur_subframes: 1,
        snow_per_m3: 0.0,
        snow_radius_m: 0.002,
        shadows: true,
        distortion_k: [0.0; 2],
    }
}

/// The water presets (docs/rendering.md gives the sources of the numbers).
pub const PRESETS: &[Preset] = &[
    Preset {
        name: "clear-spring",
        what: "a clear freshwater spring (about Jerlov type I): blue-green, red gone in metres",
        optics: || {
            let mut o = base(
                "clear-spring",
                [0.40, 0.07, 0.04],
                [0.02, 0.03, 0.04],
                [0.02, 0.16, 0.22],
                [0.36, 0.07, 0.03],
                1.0,
            );
            o.snow_per_m3 = 50.0;
            o
        },
    },
    Preset {
        name: "tank",
        what: "an indoor lab tank: clear tap water, dim room light, the paper's first trials",
        optics: || base("tank", [0.35, 0.08, 0.06], [0.01, 0.015, 0.02], [0.05, 0.18, 0.20], [0.35, 0.08, 0.06], 0.6),
    },
    Preset {
        name: "coastal",
        what: "turbid green coastal water (about Jerlov coastal 3C)",
        optics: || {
            let mut o =
                base("coastal", [0.60, 0.30, 0.45], [0.15, 0.20, 0.20], [0.04, 0.22, 0.18], [0.55, 0.28, 0.40], 1.0);
            o.snow_per_m3 = 500.0;
            o
        },
    },
    Preset {
        name: "silty-cave",
        what: "a cave at night, silt in suspension: no daylight, strong backscatter, snow",
        optics: || {
            let mut o =
                base("silty-cave", [0.90, 0.60, 0.70], [0.40, 0.45, 0.45], [0.10, 0.12, 0.10], [0.9, 0.6, 0.7], 0.0);
            o.snow_per_m3 = 2000.0;
            o.gain = 2.0;
            o
        },
    },
];

/// A preset's model by name.
pub fn preset(name: &str) -> Option<Optics> {
    PRESETS.iter().find(|p| p.name == name).map(|p| (p.optics)())
}

impl OpticsSpec {
    /// The preset with the overrides applied, validated. An error is `(key, why)` with the
    /// key relative to `[optics]` (`beta_d_per_m`, `lights[1].half_angle_deg`, ...).
    pub fn resolve(&self) -> Result<Optics, (String, String)> {
        let name = self.water.as_deref().unwrap_or("tank");
        let mut o = preset(name).ok_or_else(|| {
            let names: Vec<&str> = PRESETS.iter().map(|p| p.name).collect();
            ("water".to_string(), format!("no water preset `{name}`; expected one of {}", names.join(", ")))
        })?;
        macro_rules! set {
            ($f:ident) => {
                if let Some(v) = &self.$f {
                    o.$f = v.clone();
                }
            };
        }
        set!(beta_d_per_m);
        set!(beta_b_per_m);
        set!(b_inf_rgb);
        set!(kd_per_m);
        set!(daylight);
        set!(lights_on);
        set!(lights);
        set!(exposure);
        set!(gain);
        set!(full_well_e);
        set!(read_noise_e);
        set!(vignetting);
        set!(exposure_time_s);
        set!(blur_subframes);
        set!(snow_per_m3);
        set!(snow_radius_m);
        set!(shadows);
        set!(distortion_k);
        o.validate()?;
        Ok(o)
    }
}

impl Optics {
    /// Range checks; an error names the key (relative to `[optics]`).
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |k: &str, why: &str| Err((k.to_string(), why.to_string()));
        let nonneg3 = |v: &[f64; 3]| v.iter().all(|x| x.is_finite() && *x >= 0.0);
        for (k, v, max) in [
            ("beta_d_per_m", &self.beta_d_per_m, 20.0),
            ("beta_b_per_m", &self.beta_b_per_m, 20.0),
            ("kd_per_m", &self.kd_per_m, 20.0),
            ("b_inf_rgb", &self.b_inf_rgb, 1.0),
        ] {
            if !nonneg3(v) || v.iter().any(|x| *x > max) {
                return bad(k, &format!("each channel must be in [0, {max}]"));
            }
        }
        for (k, v, lo, hi) in [
            ("daylight", self.daylight, 0.0, 100.0),
            ("exposure", self.exposure, 0.0, 100.0),
            ("gain", self.gain, 0.0, 100.0),
            ("read_noise_e", self.read_noise_e, 0.0, 1e4),
            ("vignetting", self.vignetting, 0.0, 1.0),
            ("exposure_time_s", self.exposure_time_s, 0.0, 1.0),
            ("snow_per_m3", self.snow_per_m3, 0.0, 1e5),
            ("snow_radius_m", self.snow_radius_m, 0.0, 0.05),
        ] {
            if !(v >= lo && v <= hi) {
                return bad(k, &format!("must be in [{lo}, {hi}], got {v}"));
            }
        }
        if !(self.exposure > 0.0 && self.gain > 0.0) {
            return bad(if self.exposure > 0.0 { "gain" } else { "exposure" }, "must be > 0");
        }
        if !(self.full_well_e >= 1.0 && self.full_well_e <= 1e7) {
            return bad("full_well_e", &format!("must be in [1, 1e7], got {}", self.full_well_e));
        }
        if !(1..=32).contains(&self.blur_subframes) {
            return bad("blur_subframes", "must be in 1..=32");
        }
        if !self.distortion_k.iter().all(|k| k.is_finite() && k.abs() <= 0.5) {
            return bad("distortion_k", &format!("each of k1, k2 must be in [-0.5, 0.5], got {:?}", self.distortion_k));
        }
        if self.lights.len() > 8 {
            return bad("lights", "at most 8 lights");
        }
        for (i, l) in self.lights.iter().enumerate() {
            let k = |f: &str| format!("lights[{i}].{f}");
            if !l.pos_body_m.iter().all(|x| x.is_finite() && x.abs() < 5.0) {
                return Err((k("pos_body_m"), "must be finite, within 5 m of the body origin".into()));
            }
            let n = l.dir_body.iter().map(|x| x * x).sum::<f64>().sqrt();
            if !(n.is_finite() && n > 1e-9) {
                return Err((k("dir_body"), "must be a non-zero finite vector".into()));
            }
            if !(l.half_angle_deg > 0.0 && l.half_angle_deg <= 90.0) {
                return Err((k("half_angle_deg"), format!("must be in (0, 90], got {}", l.half_angle_deg)));
            }
            if !(l.falloff_exp >= 0.0 && l.falloff_exp <= 100.0) {
                return Err((k("falloff_exp"), format!("must be in [0, 100], got {}", l.falloff_exp)));
            }
            if !(l.intensity >= 0.0 && l.intensity <= 1e3) {
                return Err((k("intensity"), format!("must be in [0, 1000], got {}", l.intensity)));
            }
        }
        Ok(())
    }

    /// The lights in NED for a body at `body_ned_m` with rotation body -> NED `r_nb`.
    pub fn lit(&self, body_ned_m: &Vec3, r_nb: &Mat3, cam_ned_m: &Vec3) -> Lit {
        let lights = if self.lights_on {
            self.lights
                .iter()
                .filter(|l| l.intensity > 0.0)
                .map(|l| {
                    let half = l.half_angle_deg.to_radians();
                    LightNed {
                        pos: body_ned_m + r_nb * Vec3::from(l.pos_body_m),
                        dir: (r_nb * Vec3::from(l.dir_body)).normalize(),
                        cos_half: half.cos(),
                        // the last 10 % of the cone fades out smoothly
                        cos_soft: (0.9 * half).cos(),
                        falloff: l.falloff_exp,
                        falloff_int: (l.falloff_exp.fract() == 0.0 && l.falloff_exp <= 16.0)
                            .then_some(l.falloff_exp as i32),
                        intensity: l.intensity,
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        let z = cam_ned_m.z.max(0.0);
        let amb = std::array::from_fn(|c| self.daylight * (-(self.kd_per_m[c] * z)).exp() * self.b_inf_rgb[c]);
        Lit { optics: self.clone(), lights, cam: *cam_ned_m, ambient_veil: amb }
    }
}

/// A light in NED.
#[derive(Debug, Clone, Copy)]
pub struct LightNed {
    pos: Vec3,
    dir: Vec3,
    cos_half: f64,
    cos_soft: f64,
    falloff: f64,
    /// `falloff` when it is a small integer (powi is several times cheaper than powf).
    falloff_int: Option<i32>,
    intensity: f64,
}

impl LightNed {
    /// Intensity towards the unit direction `l` (from the light), cone and falloff applied.
    fn towards(&self, l: &Vec3) -> f64 {
        let c = l.dot(&self.dir);
        if c <= self.cos_half {
            return 0.0;
        }
        let mut i = self.intensity;
        match self.falloff_int {
            Some(0) => {}
            Some(k) => i *= c.powi(k),
            None => i *= c.powf(self.falloff),
        }
        if c < self.cos_soft {
            let s = (c - self.cos_half) / (self.cos_soft - self.cos_half);
            i *= s * s * (3.0 - 2.0 * s);
        }
        i
    }
}

/// The model with its lights placed for one frame.
#[derive(Debug, Clone)]
pub struct Lit {
    /// The parameters.
    pub optics: Optics,
    lights: Vec<LightNed>,
    cam: Vec3,
    /// B_inf scaled by the daylight at the camera's depth, per channel.
    ambient_veil: [f64; 3],
}

/// Nearest a light may be to what it lights, m (keeps 1/d^2 finite at the lamp).
const MIN_LIGHT_DIST_M: f64 = 0.05;

impl Lit {
    /// The lights that are on, in NED: (position, unit axis, cone half-angle in rad), in the
    /// order [`Lit::surface_shadowed`] numbers them.
    pub fn lamps(&self) -> Vec<(Vec3, Vec3, f64)> {
        self.lights.iter().map(|l| (l.pos, l.dir, l.cos_half.clamp(-1.0, 1.0).acos())).collect()
    }

    /// Irradiance per channel at `p` on a surface with unit normal `n` (NED); `n = None`
    /// for a particle (no cosine term).
    pub fn irradiance(&self, p: &Vec3, n: Option<&Vec3>) -> [f64; 3] {
        let o = &self.optics;
        let mut e = [0.0; 3];
        if o.daylight > 0.0 {
            // diffuse downwelling light: (1 + n.up)/2 of it reaches a surface facing n
            let f = n.map_or(1.0, |n| 0.5 * (1.0 - n.z));
            let z = p.z.max(0.0);
            for (c, ec) in e.iter_mut().enumerate() {
                *ec += o.daylight * f * (-(o.kd_per_m[c] * z)).exp();
            }
        }
        for l in &self.lights {
            let v = p - l.pos;
            let d = v.norm().max(MIN_LIGHT_DIST_M);
            let u = v / d;
            let cos_in = n.map_or(1.0, |n| -n.dot(&u));
            if cos_in <= 0.0 {
                continue;
            }
            let i = l.towards(&u);
            if i <= 0.0 {
                continue;
            }
            let k = i * cos_in / (d * d);
            for (c, ec) in e.iter_mut().enumerate() {
                *ec += k * (-(o.beta_d_per_m[c] * d)).exp();
            }
        }
        e
    }

    /// Radiance at the camera from a surface of albedo `rho` (0..1) at `p` (normal `n`) seen
    /// at range `r_m`, without the spotlight backscatter (added per pixel from [`ScatterTable`]).
    pub fn surface(&self, rho: [f64; 3], p: &Vec3, n: &Vec3, r_m: f64) -> [f64; 3] {
        self.surface_shadowed(rho, p, n, r_m, |_, _| 1.0)
    }

    /// [`Lit::surface`] where the fraction `lit_by(j, p)` (0 to 1) of light `j` reaches `p` (shadows).
    pub fn surface_shadowed<F: Fn(usize, &Vec3) -> f64>(
        &self,
        rho: [f64; 3],
        p: &Vec3,
        n: &Vec3,
        r_m: f64,
        lit_by: F,
    ) -> [f64; 3] {
        // the irradiance of [`Lit::irradiance`] with each path's attenuation folded into one
        // exponential with the way back to the camera: exp(-(K_d z + beta_D r)) for daylight,
        // exp(-beta_D (d + r)) for a lamp at distance d
        let o = &self.optics;
        let mut l = [0.0; 3];
        if o.daylight > 0.0 {
            let f = 0.5 * (1.0 - n.z);
            let z = p.z.max(0.0);
            for (c, lc) in l.iter_mut().enumerate() {
                *lc += o.daylight * f * exp_f32(-(o.kd_per_m[c] * z + o.beta_d_per_m[c] * r_m));
            }
        }
        for (j, lamp) in self.lights.iter().enumerate() {
            let v = p - lamp.pos;
            let d = v.norm().max(MIN_LIGHT_DIST_M);
            let u = v / d;
            let cos_in = -n.dot(&u);
            if cos_in <= 0.0 {
                continue;
            }
            let i = lamp.towards(&u);
            if i <= 0.0 {
                continue;
            }
            let vis = lit_by(j, p);
            if vis <= 0.0 {
                continue;
            }
            let k = vis * i * cos_in / (d * d);
            for (c, lc) in l.iter_mut().enumerate() {
                *lc += k * exp_f32(-(o.beta_d_per_m[c] * (d + r_m)));
            }
        }
        std::array::from_fn(|c| rho[c] * l[c] + self.veil(c, r_m))
    }

    /// Radiance of a self-lit patch (the sky through the surface) of radiance `l0` at range `r_m`
    /// (infinite: open water, the veil alone).
    pub fn emitter(&self, l0: [f64; 3], r_m: f64) -> [f64; 3] {
        let o = &self.optics;
        if r_m.is_infinite() {
            return std::array::from_fn(|c| self.veil(c, r_m));
        }
        std::array::from_fn(|c| l0[c] * exp_f32(-(o.beta_d_per_m[c] * r_m)) + self.veil(c, r_m))
    }

    /// Ambient backscatter of channel `c` over range `r_m`: B_inf A (1 - exp(-beta_B r)).
    pub fn veil(&self, c: usize, r_m: f64) -> f64 {
        // no daylight (a cave, night): no veil, and no exponential to take (0 x anything
        // finite is the same 0)
        if r_m.is_infinite() || self.ambient_veil[c] == 0.0 {
            return self.ambient_veil[c];
        }
        self.ambient_veil[c] * (1.0 - exp_f32(-(self.optics.beta_b_per_m[c] * r_m)))
    }

    /// Spotlight in-scatter density along a unit ray at distance `t` from the camera, per
    /// channel (isotropic phase 1/(4 pi)), attenuated back to the camera.
    fn in_scatter(&self, d: &Vec3, t: f64) -> [f64; 3] {
        let o = &self.optics;
        let x = self.cam + d * t;
        let mut s = [0.0; 3];
        for l in &self.lights {
            let v = x - l.pos;
            let dl = v.norm().max(MIN_LIGHT_DIST_M);
            let i = l.towards(&(v / dl));
            if i <= 0.0 {
                continue;
            }
            let k = i / (4.0 * std::f64::consts::PI * dl * dl);
            for (c, sc) in s.iter_mut().enumerate() {
                *sc += k * o.beta_b_per_m[c] * (-(o.beta_d_per_m[c] * (dl + t))).exp();
            }
        }
        s
    }

    /// Whether there is any spotlight backscatter to compute.
    pub fn has_scatter(&self) -> bool {
        !self.lights.is_empty() && self.optics.beta_b_per_m.iter().any(|b| *b > 0.0)
    }
}

/// Range samples of the spotlight backscatter integral, m (denser near the lamps).
pub const SCATTER_SAMPLES: usize = 16;
/// Farthest range the spotlight backscatter is integrated to, m.
pub const SCATTER_MAX_M: f64 = 8.0;

fn scatter_t(k: usize) -> f64 {
    let f = k as f64 / (SCATTER_SAMPLES - 1) as f64;
    SCATTER_MAX_M * f * f
}

/// The spotlight backscatter integral S(r) on a coarse grid of rays (every `step` pixels),
/// as a cumulative table over [`SCATTER_SAMPLES`] ranges; pixels interpolate it bilinearly
/// across the grid and linearly in range. The integrand is smooth across the image (the
/// cone's edge is softened), so a grid of about 24 cells across is indistinguishable from
/// per-pixel integration at a fraction of the cost.
pub struct ScatterTable {
    step: usize,
    gw: usize,
    gh: usize,
    /// `cum[(gy * gw + gx) * SCATTER_SAMPLES + k]`: S up to `scatter_t(k)`, per channel.
    cum: Vec<[f32; 3]>,
    /// Whether there is any spotlight backscatter (else every lookup is zero).
    any: bool,
}

impl ScatterTable {
    /// Builds the table for `ray(u, v)` (unit NED ray through pixel coordinates u, v).
    pub fn new(lit: &Lit, w: usize, h: usize, step: usize, ray: impl Fn(f64, f64) -> Vec3 + Sync) -> Self {
        use rayon::prelude::*;
        let gw = w / step + 2;
        let gh = h / step + 2;
        let mut cum = vec![[0f32; 3]; gw * gh * SCATTER_SAMPLES];
        if lit.has_scatter() {
            cum.par_chunks_mut(SCATTER_SAMPLES).enumerate().for_each(|(i, tab)| {
                let (gx, gy) = (i % gw, i / gw);
                let d = ray((gx * step) as f64, (gy * step) as f64);
                let mut acc = [0.0f64; 3];
                let mut prev = lit.in_scatter(&d, 0.0);
                for (k, slot) in tab.iter_mut().enumerate().skip(1) {
                    let (t0, t1) = (scatter_t(k - 1), scatter_t(k));
                    let cur = lit.in_scatter(&d, t1);
                    for c in 0..3 {
                        acc[c] += 0.5 * (prev[c] + cur[c]) * (t1 - t0);
                    }
                    prev = cur;
                    *slot = [acc[0] as f32, acc[1] as f32, acc[2] as f32];
                }
            });
        }
        ScatterTable { step, gw, gh, cum, any: lit.has_scatter() }
    }

    /// S(r) at pixel (u, v) (pixel-centre coordinates).
    pub fn lookup(&self, u: f64, v: f64, r: f64) -> [f64; 3] {
        if !self.any {
            return [0.0; 3];
        }
        let (fx, fy) = (u / self.step as f64, v / self.step as f64);
        let (x0, y0) = ((fx.max(0.0) as usize).min(self.gw - 2), (fy.max(0.0) as usize).min(self.gh - 2));
        let (ax, ay) = ((fx - x0 as f64).clamp(0.0, 1.0) as f32, (fy - y0 as f64).clamp(0.0, 1.0) as f32);
        // the range's place in the table, once for the four corners
        let f = (r.min(SCATTER_MAX_M) / SCATTER_MAX_M).sqrt() * (SCATTER_SAMPLES - 1) as f64;
        let k = (f as usize).min(SCATTER_SAMPLES - 2);
        let ar = (f - k as f64) as f32;
        let at = |gx: usize, gy: usize| {
            let i = (gy * self.gw + gx) * SCATTER_SAMPLES + k;
            let (t0, t1) = (self.cum[i], self.cum[i + 1]);
            [t0[0] + (t1[0] - t0[0]) * ar, t0[1] + (t1[1] - t0[1]) * ar, t0[2] + (t1[2] - t0[2]) * ar]
        };
        let (s00, s10, s01, s11) = (at(x0, y0), at(x0 + 1, y0), at(x0, y0 + 1), at(x0 + 1, y0 + 1));
        std::array::from_fn(|c| {
            let top = s00[c] + (s10[c] - s00[c]) * ax;
            let bot = s01[c] + (s11[c] - s01[c]) * ax;
            (top + (bot - top) * ay) as f64
        })
    }
}

/// e^x in single precision, for the per-pixel attenuations: its relative error (about 1e-7)
/// is far below the sensor's 8 bits, and it takes about half the time of the double one on
/// the renderer's hot path (docs/benchmarks.md).
#[inline]
fn exp_f32(x: f64) -> f64 {
    (x as f32).exp() as f64
}

/// The sensor: radiance (scene units) of one channel at a pixel whose ray makes `cos_axis`
/// with the optical axis, to a digital number, with noise from `z_shot`, `z_read` (standard
/// normal samples; zero for a noiseless frame).
pub fn sensor_dn(o: &Optics, radiance: f64, cos_axis: f64, z_shot: f64, z_read: f64) -> u8 {
    sensor_dn_vignetted(o, radiance, vignetting(o, cos_axis), z_shot, z_read)
}

/// The vignetting factor of a pixel whose ray makes `cos_axis` with the optical axis:
/// `1 - v + v cos^4`, one value for the pixel's three channels.
#[inline]
pub fn vignetting(o: &Optics, cos_axis: f64) -> f64 {
    1.0 - o.vignetting + o.vignetting * cos_axis.powi(4)
}

/// [`sensor_dn`] with the pixel's [`vignetting`] factor `vig` given.
#[inline]
pub fn sensor_dn_vignetted(o: &Optics, radiance: f64, vig: f64, z_shot: f64, z_read: f64) -> u8 {
    // photo-electrons: full scale (255 DN at unit gain) is full_well_e
    let e = (radiance * vig * o.exposure).max(0.0) * o.full_well_e;
    let e_noisy = e + e.sqrt() * z_shot + o.read_noise_e * z_read;
    let dn = 255.0 * o.gain * e_noisy / o.full_well_e;
    (dn.clamp(0.0, 255.0) + 0.5) as u8
}

/// Where a normalised pinhole coordinate lands under radial distortion `k` (Brown's model).
pub fn distort(k: [f64; 2], x_u: [f64; 2]) -> [f64; 2] {
    let r2 = x_u[0] * x_u[0] + x_u[1] * x_u[1];
    let f = 1.0 + k[0] * r2 + k[1] * r2 * r2;
    [x_u[0] * f, x_u[1] * f]
}

/// The pinhole coordinate that [`distort`] sends to `x_d` (fixed-point iteration; the
/// distortions `validate` admits converge over a camera's field of view). `None` where the
/// iteration does not settle (outside the lens's valid field).
pub fn undistort(k: [f64; 2], x_d: [f64; 2]) -> Option<[f64; 2]> {
    let mut x = x_d;
    for _ in 0..50 {
        let r2 = x[0] * x[0] + x[1] * x[1];
        let f = 1.0 + k[0] * r2 + k[1] * r2 * r2;
        if !(f > 0.05) {
            return None;
        }
        let next = [x_d[0] / f, x_d[1] / f];
        let step = (next[0] - x[0]).abs() + (next[1] - x[1]).abs();
        x = next;
        if step < 1e-12 {
            return Some(x);
        }
    }
    let back = distort(k, x);
    ((back[0] - x_d[0]).abs() + (back[1] - x_d[1]).abs() < 1e-9).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_resolve_and_overrides_apply() {
        for p in PRESETS {
            let o = OpticsSpec { water: Some(p.name.into()), ..Default::default() }.resolve().unwrap();
            assert_eq!(o.water, p.name);
        }
        let o =
            OpticsSpec { water: Some("silty-cave".into()), gain: Some(4.0), ..Default::default() }.resolve().unwrap();
        assert_eq!(o.gain, 4.0);
        assert_eq!(o.daylight, 0.0);
        let e = OpticsSpec { water: Some("murky".into()), ..Default::default() }.resolve().unwrap_err();
        assert_eq!(e.0, "water");
        assert!(e.1.contains("silty-cave"), "{}", e.1);
        let e = OpticsSpec { beta_b_per_m: Some([0.1, -0.1, 0.1]), ..Default::default() }.resolve().unwrap_err();
        assert_eq!(e.0, "beta_b_per_m");
        let mut lights = default_lights();
        lights[1].half_angle_deg = 120.0;
        let e = OpticsSpec { lights: Some(lights), ..Default::default() }.resolve().unwrap_err();
        assert_eq!(e.0, "lights[1].half_angle_deg");
    }

    #[test]
    fn spotlight_cone_and_inverse_square() {
        let o = Optics {
            beta_d_per_m: [0.0; 3],
            daylight: 0.0,
            lights: vec![Spotlight {
                pos_body_m: [0.0; 3],
                dir_body: [0.0, 0.0, 1.0],
                half_angle_deg: 30.0,
                falloff_exp: 0.0,
                intensity: 2.0,
            }],
            ..preset("tank").unwrap()
        };
        let lit = o.lit(&Vec3::zeros(), &Mat3::identity(), &Vec3::zeros());
        let up = Vec3::new(0.0, 0.0, -1.0);
        let e1 = lit.irradiance(&Vec3::new(0.0, 0.0, 1.0), Some(&up));
        let e2 = lit.irradiance(&Vec3::new(0.0, 0.0, 2.0), Some(&up));
        assert!((e1[0] - 2.0).abs() < 1e-12 && (e2[0] - 0.5).abs() < 1e-12);
        // 45 deg off axis: outside the 30 deg cone
        assert_eq!(lit.irradiance(&Vec3::new(1.0, 0.0, 1.0), Some(&up))[1], 0.0);
    }

    #[test]
    fn sensor_is_linear_without_noise() {
        let o = Optics { vignetting: 0.0, ..preset("tank").unwrap() };
        assert_eq!(sensor_dn(&o, 0.5, 1.0, 0.0, 0.0), 128);
        assert_eq!(sensor_dn(&o, 2.0, 1.0, 0.0, 0.0), 255);
        let v = Optics { vignetting: 1.0, ..o.clone() };
        assert_eq!(sensor_dn(&v, 1.0, 0.5f64.sqrt(), 0.0, 0.0), 64); // cos^4 45 deg = 1/4
    }
}

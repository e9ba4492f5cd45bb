//! Contact with the floor, the walls and the water surface.
//!
//! The hull is represented by the eight corners of its bounding box (FRD). After every
//! integration step the corners are checked against the floor and the walls; a penetrating
//! vehicle is moved back out along the contact normal by the deepest penetration and its
//! velocity into the surface is removed (a perfectly inelastic, frictionless contact with a
//! tangential damping factor). This is a projection, not a penalty spring, so it never adds
//! energy ("never explodes"), and at the twin's speeds (< 1 m/s) and step (<= 5 ms) a step
//! moves the hull by at most 5 mm, far less than its size, so it cannot tunnel.
//!
//! At the surface the buoyant force is scaled by the submerged fraction of the hull's
//! height, so the slightly positively buoyant vehicle floats with its top just awash.
//!
//! Limitations (intentional): no rotational response to contact (the hull does not tip
//! over on a ledge), box corners rather than the real cylinder.

use crate::world::World;
use cavepi_core::frames::{Euler, Vec3};
use serde::{Deserialize, Serialize};

/// Contact geometry of the hull.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ContactParams {
    /// Bounding box of the hull and thrusters, length x width x height, m (hull 0.298 m
    /// long, 0.38 m wide with thrusters, 6.5 in = 0.165 m OD).
    pub hull_box_m: [f64; 3],
    /// Fraction of the tangential velocity kept at each contact step (0..1).
    pub tangential_keep: f64,
}

impl Default for ContactParams {
    fn default() -> Self {
        Self { hull_box_m: [0.30, 0.38, 0.17], tangential_keep: 0.98 }
    }
}

/// What the contact pass found at one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ContactState {
    /// Touching the floor.
    pub floor: bool,
    /// Touching a wall.
    pub wall: bool,
}

impl ContactParams {
    fn corners(&self) -> [Vec3; 8] {
        let [l, w, h] = self.hull_box_m;
        let mut out = [Vec3::zeros(); 8];
        let mut k = 0;
        for sx in [-0.5, 0.5] {
            for sy in [-0.5, 0.5] {
                for sz in [-0.5, 0.5] {
                    out[k] = Vec3::new(sx * l, sy * w, sz * h);
                    k += 1;
                }
            }
        }
        out
    }

    /// Buoyancy scale in [0, 1]: the submerged fraction of the hull's height at depth `d_m`.
    pub fn buoyancy_scale(&self, d_m: f64) -> f64 {
        let h = self.hull_box_m[2];
        ((d_m + 0.5 * h) / h).clamp(0.0, 1.0)
    }

    /// Resolves contact in place on `eta` (NED pose) and `nu` (FRD velocities).
    pub fn resolve(&self, world: &World, eta: &mut [f64; 6], nu: &mut [f64; 6]) -> ContactState {
        let mut state = ContactState::default();
        let att = Euler::new(eta[3], eta[4], eta[5]);
        let r = att.rot_body_to_ned();
        let mut pos = Vec3::new(eta[0], eta[1], eta[2]);
        let mut v_ned = r * Vec3::new(nu[0], nu[1], nu[2]);
        // floor: deepest corner below the floor
        let mut pen_floor = 0.0;
        let mut normal = [0.0, 0.0, -1.0];
        for c in self.corners() {
            let p = pos + r * c;
            let pen = p.z - world.floor.depth_m(p.x, p.y);
            if pen > pen_floor {
                pen_floor = pen;
                normal = world.floor.normal_ned(p.x, p.y);
            }
        }
        if pen_floor > 0.0 {
            let nrm = Vec3::from(normal); // points up, out of the floor
                                          // move out along the normal far enough to clear the vertical penetration
            pos += nrm * (pen_floor * (-nrm.z).max(0.2));
            let vn = v_ned.dot(&nrm);
            if vn < 0.0 {
                v_ned -= nrm * vn;
            }
            v_ned *= self.tangential_keep;
            state.floor = true;
        }
        // walls
        for c in self.corners() {
            let p = pos + r * c;
            if let Some((dir, pen)) = world.walls.penetration(p.x, p.y, 0.0) {
                pos.x += dir[0] * pen;
                pos.y += dir[1] * pen;
                let vn = v_ned.x * dir[0] + v_ned.y * dir[1];
                if vn < 0.0 {
                    v_ned.x -= dir[0] * vn;
                    v_ned.y -= dir[1] * vn;
                }
                state.wall = true;
            }
        }
        // surface: the hull cannot leave the water entirely
        let top = -0.5 * self.hull_box_m[2];
        if pos.z < top {
            pos.z = top;
            if v_ned.z < 0.0 {
                v_ned.z = 0.0;
            }
        }
        if state.floor || state.wall || pos.z == top {
            let vb = r.transpose() * v_ned;
            eta[0] = pos.x;
            eta[1] = pos.y;
            eta[2] = pos.z;
            nu[0] = vb.x;
            nu[1] = vb.y;
            nu[2] = vb.z;
            if state.floor || state.wall {
                for w in nu.iter_mut().skip(3) {
                    *w *= self.tangential_keep;
                }
            }
        }
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pushed_out_of_floor_and_wall() {
        let world = World::load("tank-rectangle").unwrap();
        let c = ContactParams::default();
        // 3 cm into the floor, moving down and into the east wall
        let mut eta = [1.5, 1.9, 1.5 - 0.085 + 0.03, 0.0, 0.0, 0.0];
        let mut nu = [0.0, 0.3, 0.2, 0.0, 0.0, 0.0];
        let s = c.resolve(&world, &mut eta, &mut nu);
        assert!(s.floor && s.wall);
        assert!(eta[2] <= 1.5 - 0.085 + 1e-12, "{}", eta[2]);
        assert!(eta[1] <= 2.0 - 0.19 + 1e-12, "{}", eta[1]);
        assert!(nu[1] <= 0.0 && nu[2] <= 0.0, "{nu:?}");
    }

    #[test]
    fn floats_awash() {
        let c = ContactParams::default();
        assert_eq!(c.buoyancy_scale(1.0), 1.0);
        assert_eq!(c.buoyancy_scale(-0.1), 0.0);
        assert!((c.buoyancy_scale(0.0) - 0.5).abs() < 1e-12);
    }
}

//! Physical parameters of the swimmer (SI at the boundary) and the two named presets.
//!
//! `thesis` is Tables 2–5 of the thesis as printed; `default` is the self-consistent set of
//! model.md §7.6 (Nv3 from a Stokes estimate, μ2 applied to both translational axes, yaw
//! friction from a 0.25 mm contact radius). [`SwimmerParams::consistency_warnings`] lists what
//! is physically inconsistent about a parameter set (model.md §7.4) so callers can log it.

use serde::{Deserialize, Serialize};

use super::ModelError;
use crate::units;

/// Density of water, kg/m³ (thrust law, model.md §7.1).
pub const WATER_DENSITY: f64 = 1000.0;
/// Standard gravity, m/s² (used only for the friction sanity check).
const GRAVITY: f64 = 9.81;

/// Box geometry and density of the swimmer body (thesis Table 2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// Length along the surge axis, m.
    pub length: f64,
    /// Width along the sway axis, m.
    pub width: f64,
    /// Height, m.
    pub height: f64,
    /// Average density, kg/m³.
    pub density: f64,
}

impl Geometry {
    /// Thesis Table 2: 950 × 460 × 340 µm, 1010 kg/m³.
    pub const THESIS: Geometry = Geometry {
        length: 9.5e-4,
        width: 4.6e-4,
        height: 3.4e-4,
        density: 1010.0,
    };

    /// Mass m = ρ_s L W H, kg.
    pub fn mass(&self) -> f64 {
        self.density * self.length * self.width * self.height
    }

    /// Yaw inertia of a cuboid about its vertical axis, I0 = m (L² + W²) / 12, kg·m².
    pub fn inertia(&self) -> f64 {
        self.mass() * (self.length.powi(2) + self.width.powi(2)) / 12.0
    }

    /// Volume, m³.
    pub fn volume(&self) -> f64 {
        self.length * self.width * self.height
    }
}

/// One set of identical bubble tubes driven at one frequency (thesis Table 3, model.md §7.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Tube {
    /// Inner diameter, m.
    pub diameter: f64,
    /// Drive frequency, Hz.
    pub frequency: f64,
    /// Lever arm of the thrust about the centre of mass, m (0 for the forward tube).
    pub lever_arm: f64,
    /// Number of tubes in the set (2 for a centrosymmetric couple).
    pub count: u32,
}

impl Tube {
    /// Cross-sectional area A = π D² / 4, m².
    pub fn area(&self) -> f64 {
        std::f64::consts::PI * self.diameter * self.diameter / 4.0
    }

    /// Thrust coefficient k_F = 0.8 ρ_w A of F = k_F (Amp f)² (thesis eq. 3.2.10), kg/m.
    pub fn thrust_coefficient(&self) -> f64 {
        0.8 * WATER_DENSITY * self.area()
    }
}

/// The three tube sets: forward thrust, counter-clockwise torque, clockwise torque.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TubeSet {
    /// Forward-thrust tube (5300 Hz; cannot reverse).
    pub fwd: Tube,
    /// Tube pair producing counter-clockwise (positive) torque (8300 Hz).
    pub ccw: Tube,
    /// Tube pair producing clockwise (negative) torque (8300 Hz).
    pub cw: Tube,
}

impl Default for TubeSet {
    /// 100 µm tubes; forward at 5300 Hz, both torque pairs at 8300 Hz with lever arm 0.35 mm
    /// (model.md §7.2: the thesis gives no lever arm; 0.35 mm is an assumption).
    fn default() -> Self {
        let torque = Tube {
            diameter: 100e-6,
            frequency: 8300.0,
            lever_arm: 3.5e-4,
            count: 2,
        };
        TubeSet {
            fwd: Tube {
                diameter: 100e-6,
                frequency: 5300.0,
                lever_arm: 0.0,
                count: 1,
            },
            ccw: torque,
            cw: torque,
        }
    }
}

/// Swimmer parameters in SI units; the plant of thesis eq. 3.2.1–3.2.7 (model.md §1.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SwimmerParams {
    /// Mass m, kg.
    pub mass: f64,
    /// Yaw inertia I0, kg·m².
    pub inertia: f64,
    /// Surge drag Xv1, N·s/m.
    pub xv1: f64,
    /// Sway drag Yv2, N·s/m.
    pub yv2: f64,
    /// Yaw drag Nv3, N·m·s.
    pub nv3: f64,
    /// Coulomb friction [surge N, sway N, yaw N·m].
    pub friction: [f64; 3],
    /// Friction smoothing σ(v) = tanh(v/ε): [translational m/s, yaw rad/s].
    pub friction_eps: [f64; 2],
    /// Body width used to normalise position errors (thesis Fig. 10), m.
    pub width: f64,
    /// Body length, m (heading term of the ρ-fit objective).
    pub length: f64,
    /// Bubble tubes.
    pub tubes: TubeSet,
}

/// The named parameter presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
#[schema(as = PresetDto)]
pub enum Preset {
    /// model.md §7.6: self-consistent parameters (the production default).
    #[default]
    Default,
    /// Thesis Tables 2–5 as printed (physically inconsistent; for reproduction).
    Thesis,
}

impl SwimmerParams {
    /// Parameters of a named preset.
    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Default => Self::default_preset(),
            Preset::Thesis => Self::thesis(),
        }
    }

    /// model.md §7.6, the self-consistent default set.
    pub fn default_preset() -> Self {
        let g = Geometry::THESIS;
        SwimmerParams {
            mass: g.mass(),
            inertia: g.inertia(),
            xv1: 1.3118e-6,
            yv2: 4.5913e-6,
            nv3: 1.0e-12,
            friction: [2.7767e-9, 2.7767e-9, 6.94e-13],
            friction_eps: [2e-5, 0.05],
            width: g.width,
            length: g.length,
            tubes: TubeSet::default(),
        }
    }

    /// Thesis Tables 2–5 as printed: Nv3 = 1.1918e-8 and μ = (1.7165e-5, 2.7767e-9, 1.6287e-6).
    /// See [`Self::consistency_warnings`] for why these cannot describe the real swimmer.
    pub fn thesis() -> Self {
        SwimmerParams {
            nv3: 1.1918e-8,
            friction: [1.7165e-5, 2.7767e-9, 1.6287e-6],
            ..Self::default_preset()
        }
    }

    /// Checks that every value is finite and physically admissible.
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = [
            ("mass", self.mass),
            ("inertia", self.inertia),
            ("xv1", self.xv1),
            ("yv2", self.yv2),
            ("nv3", self.nv3),
            ("width", self.width),
            ("length", self.length),
            ("friction_eps[0]", self.friction_eps[0]),
            ("friction_eps[1]", self.friction_eps[1]),
        ];
        for (name, v) in positive {
            if !v.is_finite() {
                return Err(ModelError::NonFinite(name));
            }
            if v <= 0.0 {
                return Err(ModelError::NotPositive(name, v));
            }
        }
        for (i, &v) in self.friction.iter().enumerate() {
            const NAMES: [&str; 3] = ["friction[0]", "friction[1]", "friction[2]"];
            if !v.is_finite() {
                return Err(ModelError::NonFinite(NAMES[i]));
            }
            if v < 0.0 {
                return Err(ModelError::Negative(NAMES[i], v));
            }
        }
        for (name, t) in [
            ("tubes.fwd", self.tubes.fwd),
            ("tubes.ccw", self.tubes.ccw),
            ("tubes.cw", self.tubes.cw),
        ] {
            if !(t.diameter.is_finite() && t.diameter > 0.0) {
                return Err(ModelError::NotPositive(name, t.diameter));
            }
            if !(t.frequency.is_finite() && t.frequency > 0.0) {
                return Err(ModelError::NotPositive(name, t.frequency));
            }
            if !(t.lever_arm.is_finite() && t.lever_arm >= 0.0) || t.count == 0 {
                return Err(ModelError::Negative(name, t.lever_arm));
            }
        }
        if self.tubes.ccw.lever_arm <= 0.0 || self.tubes.cw.lever_arm <= 0.0 {
            return Err(ModelError::NotPositive("tubes.lever_arm", 0.0));
        }
        Ok(())
    }

    /// Returns a validated copy.
    pub fn validated(self) -> Result<Self, ModelError> {
        self.validate().map(|()| self)
    }

    /// Physically inconsistent values (model.md §7.4), as human-readable warnings.
    pub fn consistency_warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        // Net normal force on the glass: (ρ_s − ρ_w) V g with V = m/ρ_s (Table 2 density).
        let volume = self.mass / Geometry::THESIS.density;
        let net_normal = (Geometry::THESIS.density - WATER_DENSITY) * volume * GRAVITY;
        let max_thrust = max_tube_thrust(&self.tubes.fwd);
        if self.friction[0] > 10.0 * net_normal || self.friction[0] > max_thrust {
            w.push(format!(
                "surge friction {:.3e} N exceeds the net normal force {:.3e} N and the maximum \
                 thrust {:.3e} N: the swimmer could never move (thesis Table 5 μ1)",
                self.friction[0], net_normal, max_thrust
            ));
        }
        let max_torque = max_tube_thrust(&self.tubes.ccw)
            * self.tubes.ccw.lever_arm
            * self.tubes.ccw.count as f64;
        if self.friction[2] > max_torque {
            w.push(format!(
                "yaw friction {:.3e} N·m exceeds the largest tube torque {:.3e} N·m (thesis Table 5 μ3)",
                self.friction[2], max_torque
            ));
        }
        // Stokes rotational drag of an equal-volume sphere, 8π μ a³ with μ = 1 mPa·s.
        let a = (3.0 * volume / (4.0 * std::f64::consts::PI)).cbrt();
        let stokes = 8.0 * std::f64::consts::PI * 1e-3 * a.powi(3);
        if self.nv3 > 1e3 * stokes {
            w.push(format!(
                "yaw drag Nv3 = {:.3e} N·m·s is {:.0}x the Stokes estimate {:.2e}; I0/Nv3 = {:.2e} s \
                 makes turning at 0.25 rad/s need a torque no tube can make (thesis Table 4)",
                self.nv3,
                self.nv3 / stokes,
                stokes,
                self.inertia / self.nv3
            ));
        }
        w
    }

    /// The same parameters in internal mm·mg·s units.
    pub fn to_plant(&self) -> Plant {
        Plant {
            m: self.mass * units::MASS,
            i0: self.inertia * units::INERTIA,
            xv1: self.xv1 * units::LINEAR_DRAG,
            yv2: self.yv2 * units::LINEAR_DRAG,
            nv3: self.nv3 * units::ROTATIONAL_DRAG,
            ffr: [
                self.friction[0] * units::FORCE,
                self.friction[1] * units::FORCE,
                self.friction[2] * units::TORQUE,
            ],
            v_eps: self.friction_eps[0] * units::LENGTH,
            w_eps: self.friction_eps[1],
        }
    }
}

impl Default for SwimmerParams {
    fn default() -> Self {
        Self::default_preset()
    }
}

/// Largest thrust a tube can make if the bubble amplitude equals its radius (an upper bound).
fn max_tube_thrust(t: &Tube) -> f64 {
    let amp = t.diameter / 2.0;
    t.thrust_coefficient() * (amp * t.frequency).powi(2)
}

/// Plant coefficients in internal mm·mg·s units; what the dynamics and estimators use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plant {
    /// Mass, mg.
    pub m: f64,
    /// Yaw inertia, mg·mm².
    pub i0: f64,
    /// Surge drag, nN·s/mm.
    pub xv1: f64,
    /// Sway drag, nN·s/mm.
    pub yv2: f64,
    /// Yaw drag, nN·mm·s.
    pub nv3: f64,
    /// Coulomb friction [surge nN, sway nN, yaw nN·mm].
    pub ffr: [f64; 3],
    /// Translational friction smoothing, mm/s.
    pub v_eps: f64,
    /// Yaw friction smoothing, rad/s.
    pub w_eps: f64,
}

impl Plant {
    /// Yaw damping rate a = Nv3 / I0, 1/s (8.55e5 with the thesis's Nv3; 72 for the default).
    pub fn yaw_rate_constant(&self) -> f64 {
        self.nv3 / self.i0
    }

    /// True when any friction coefficient is non-zero.
    pub fn has_friction(&self) -> bool {
        self.ffr.iter().any(|&f| f != 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_the_thesis_preset_is_flagged() {
        let d = SwimmerParams::default_preset();
        d.validate().unwrap();
        assert!(
            d.consistency_warnings().is_empty(),
            "{:?}",
            d.consistency_warnings()
        );
        let t = SwimmerParams::thesis();
        t.validate().unwrap();
        let w = t.consistency_warnings();
        assert_eq!(w.len(), 3, "{w:?}"); // μ1, μ3 and Nv3 (model.md §7.4)
        // Derived mass and inertia of Table 2 (model.md §3.3).
        assert!((d.mass - 1.5007e-7).abs() < 1e-11);
        assert!((d.inertia - 1.3932e-14).abs() < 1e-18);
        // Time constants of model.md §7.6: m/Xv1 = 0.114 s, I0/Nv3 = 0.0139 s.
        let p = d.to_plant();
        assert!((p.m / p.xv1 - 0.1144).abs() < 1e-3);
        assert!((1.0 / p.yaw_rate_constant() - 0.0139).abs() < 1e-4);
    }

    #[test]
    fn invalid_parameters_are_typed_errors_naming_the_field() {
        let ok = SwimmerParams::default_preset();
        let cases: [(SwimmerParams, ModelError); 5] = [
            (
                SwimmerParams { mass: -1e-7, ..ok },
                ModelError::NotPositive("mass", -1e-7),
            ),
            (
                SwimmerParams {
                    inertia: f64::NAN,
                    ..ok
                },
                ModelError::NonFinite("inertia"),
            ),
            (
                SwimmerParams { nv3: 0.0, ..ok },
                ModelError::NotPositive("nv3", 0.0),
            ),
            (
                SwimmerParams {
                    friction: [0.0, -1.0, 0.0],
                    ..ok
                },
                ModelError::Negative("friction[1]", -1.0),
            ),
            (
                SwimmerParams {
                    friction_eps: [f64::INFINITY, 0.05],
                    ..ok
                },
                ModelError::NonFinite("friction_eps[0]"),
            ),
        ];
        for (p, want) in cases {
            assert_eq!(p.validate(), Err(want));
        }
    }
}

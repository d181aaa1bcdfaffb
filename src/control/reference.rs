//! Reference trajectories and the reference signals of model.md §6.2.
//!
//! A path generator gives `p_r` and its first four time derivatives analytically; from them
//! [`ReferenceSignals::from_path`] builds the heading `φ_r = atan2(g)`, `g = p̈_r + a ṗ_r`
//! (`a = Yv2/m`), the body-frame reference velocities, `F_1r` and the feed-forward. The heading
//! makes the reference satisfy the sway row of the model, i.e. be feasible for the
//! underactuated swimmer. Internal units: mm, s, rad.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::{ControlError, unwrap_near};
use crate::model::{GeneralizedForce, Plant, dynamics::smooth_sign};

/// Centre of the 7.29 mm ultrasound field of view with the origin at its corner, mm.
pub const FOV_CENTER: [f64; 2] = [3.645, 3.645];

/// `p_r` and its first four time derivatives: `d[k] = dᵏ p_r / dtᵏ` (mm/sᵏ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathDerivatives {
    /// `[p, ṗ, p̈, p⃛, p⁗]`.
    pub d: [Vector2<f64>; 5],
}

/// Figure-8 `x = cx + ax sin(Ωt)`, `y = cy + ay sin(2Ωt)` (model.md §6.2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Figure8 {
    /// Centre, mm.
    pub center: [f64; 2],
    /// x amplitude, mm.
    pub ax: f64,
    /// y amplitude, mm.
    pub ay: f64,
    /// Ω, rad/s.
    pub omega: f64,
}

impl Default for Figure8 {
    /// 2.5 mm × 1.5 mm, Ω = 2π/40 s⁻¹, centred in the field of view (model.md §6.2).
    fn default() -> Self {
        Figure8 {
            center: FOV_CENTER,
            ax: 2.5,
            ay: 1.5,
            omega: std::f64::consts::TAU / 40.0,
        }
    }
}

/// Circle `p = c + R [cos(ωt + phase), sin(ωt + phase)]`; ω > 0 runs counter-clockwise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Circle {
    /// Centre, mm.
    pub center: [f64; 2],
    /// Radius, mm.
    pub radius: f64,
    /// Angular rate ω, rad/s (sign = direction).
    pub omega: f64,
    /// Phase at t = 0, rad.
    pub phase: f64,
}

impl Default for Circle {
    /// The circle scenario of model.md §7.6: R = 2 mm at 0.25 rad/s (0.5 mm/s) around the
    /// field-of-view centre, starting at (3.645, 1.645) mm heading along +x.
    fn default() -> Self {
        Circle {
            center: FOV_CENTER,
            radius: 2.0,
            omega: 0.25,
            phase: -std::f64::consts::FRAC_PI_2,
        }
    }
}

/// Stop: the controller commands zero thrust and zero torque (all tubes off).
///
/// A fixed point is **not** a feasible reference for the underactuated law (`g = 0`, so
/// `φ_r` is undefined), so `Hold` does not steer towards `point`: the swimmer coasts to
/// rest under drag and friction wherever it is (with the default friction within ~0.03 s
/// and ~10 µm). `point` is used only to report the position error. For active station
/// keeping near a point, track a small slow [`Circle`] around it instead.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Hold {
    /// Point the position error is measured from, mm.
    pub point: [f64; 2],
}

/// A reference, as a service configures it (`{"kind": "figure8", ...}`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Reference {
    /// [`Figure8`].
    Figure8(Figure8),
    /// [`Circle`].
    Circle(Circle),
    /// [`Hold`] (zero command).
    Hold(Hold),
}

impl Default for Reference {
    fn default() -> Self {
        Reference::Figure8(Figure8::default())
    }
}

/// `A ω^k sin(ωt + φ + kπ/2)`, the k-th derivative of `A sin(ωt + φ)`.
fn sin_deriv(amp: f64, w: f64, arg: f64, k: i32) -> f64 {
    amp * w.powi(k) * (arg + k as f64 * std::f64::consts::FRAC_PI_2).sin()
}

impl Reference {
    /// Checks that the parameters are finite and the path is feasible (`g` never vanishes).
    pub fn validate(&self, plant: &Plant) -> Result<(), ControlError> {
        let (center, numbers): ([f64; 2], Vec<(&'static str, f64)>) = match self {
            Reference::Figure8(r) => (
                r.center,
                vec![("ax", r.ax), ("ay", r.ay), ("omega", r.omega)],
            ),
            Reference::Circle(r) => (
                r.center,
                vec![("radius", r.radius), ("omega", r.omega), ("phase", r.phase)],
            ),
            Reference::Hold(h) => (h.point, vec![]),
        };
        for (name, v) in [("center.x", center[0]), ("center.y", center[1])]
            .into_iter()
            .chain(numbers)
        {
            if !v.is_finite() {
                return Err(ControlError::NonFinite(name));
            }
            if name != "phase" && !name.starts_with("center") && v == 0.0 {
                return Err(ControlError::Zero(name));
            }
        }
        if let Some(period) = self.period() {
            // Sampled over one period, g must stay well away from zero and must not swing
            // round between samples (φ_r defined and continuous; a near-zero crossing of g
            // flips φ_r by ~π, i.e. tens of rad/s, which no swimmer can follow).
            let a = plant.yv2 / plant.m;
            let n = 2048;
            let g_at = |i: usize| {
                let d = self.path(period * i as f64 / n as f64).d;
                d[2] + a * d[1]
            };
            let (mut gmin, mut gmax, mut turn) = (f64::INFINITY, 0.0f64, 0.0f64);
            let mut prev = g_at(n - 1);
            for i in 0..n {
                let g = g_at(i);
                gmin = gmin.min(g.norm());
                gmax = gmax.max(g.norm());
                turn = turn.max((prev.x * g.y - prev.y * g.x).atan2(prev.dot(&g)).abs());
                prev = g;
            }
            if !(gmin > 1e-3 * gmax && turn < std::f64::consts::FRAC_PI_4) {
                return Err(ControlError::InfeasibleReference {
                    t: f64::NAN,
                    g_norm: gmin,
                });
            }
        }
        Ok(())
    }

    /// Period of a moving reference, s (`None` for `Hold`).
    pub fn period(&self) -> Option<f64> {
        match self {
            Reference::Figure8(r) => Some(std::f64::consts::TAU / r.omega.abs()),
            Reference::Circle(r) => Some(std::f64::consts::TAU / r.omega.abs()),
            Reference::Hold(_) => None,
        }
    }

    /// `p_r(t)` and its first four derivatives (analytic).
    pub fn path(&self, t: f64) -> PathDerivatives {
        let mut d = [Vector2::zeros(); 5];
        match self {
            Reference::Figure8(r) => {
                for (k, dk) in d.iter_mut().enumerate() {
                    *dk = Vector2::new(
                        sin_deriv(r.ax, r.omega, r.omega * t, k as i32),
                        sin_deriv(r.ay, 2.0 * r.omega, 2.0 * r.omega * t, k as i32),
                    );
                }
                d[0] += Vector2::from(r.center);
            }
            Reference::Circle(r) => {
                let th = r.omega * t + r.phase;
                let half_pi = std::f64::consts::FRAC_PI_2;
                for (k, dk) in d.iter_mut().enumerate() {
                    // cos θ = sin(θ + π/2)
                    *dk = Vector2::new(
                        sin_deriv(r.radius, r.omega, th + half_pi, k as i32),
                        sin_deriv(r.radius, r.omega, th, k as i32),
                    );
                }
                d[0] += Vector2::from(r.center);
            }
            Reference::Hold(h) => d[0] = Vector2::from(h.point),
        }
        PathDerivatives { d }
    }

    /// The reference signals at `t` for `plant`, with `φ_r` in (−π, π] (see
    /// [`ReferenceSignals::unwrapped_near`] for continuous unwrapping). Fails for `Hold` and
    /// wherever `g` vanishes.
    pub fn signals(&self, plant: &Plant, t: f64) -> Result<ReferenceSignals, ControlError> {
        ReferenceSignals::from_path(&self.path(t), plant.yv2 / plant.m, t)
    }
}

/// The signals of model.md §6.2 at one instant (mm, s, rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReferenceSignals {
    /// Time, s.
    pub t: f64,
    /// `p_r`, mm.
    pub p: Vector2<f64>,
    /// `ṗ_r`, mm/s.
    pub p_dot: Vector2<f64>,
    /// `p̈_r`, mm/s².
    pub p_ddot: Vector2<f64>,
    /// `φ_r = atan2(g_y, g_x)`, rad.
    pub phi: f64,
    /// `v_3r = φ̇_r = (g × ġ)/|g|²`, rad/s.
    pub v3: f64,
    /// `v̇_3r = (g × g̈)/|g|² − 2 (g·ġ)(g × ġ)/|g|⁴`, rad/s².
    pub v3_dot: f64,
    /// `v_1r = [cos φ_r, sin φ_r]·ṗ_r`, mm/s.
    pub v1: f64,
    /// `v_2r = [−sin φ_r, cos φ_r]·ṗ_r`, mm/s.
    pub v2: f64,
    /// `F_1r = [cos φ_r, sin φ_r]·p̈_r` (reference surge net acceleration), mm/s².
    pub f1: f64,
    /// Sway drift rate `a = Yv2/m` used for `g`, 1/s.
    pub a: f64,
}

impl ReferenceSignals {
    /// Builds the signals of model.md §6.2 from the path derivatives, with `a = Yv2/m`.
    pub fn from_path(path: &PathDerivatives, a: f64, t: f64) -> Result<Self, ControlError> {
        let d = &path.d;
        let g = d[2] + a * d[1];
        let gd = d[3] + a * d[2];
        let gdd = d[4] + a * d[3];
        let g2 = g.norm_squared();
        let scale = d[2].norm() + a * d[1].norm();
        let defined = g2.is_finite() && g2.sqrt() > 1e-9 * scale.max(1e-300);
        if !defined {
            return Err(ControlError::InfeasibleReference {
                t,
                g_norm: g2.sqrt(),
            });
        }
        let cross = |u: Vector2<f64>, v: Vector2<f64>| u.x * v.y - u.y * v.x;
        let phi = g.y.atan2(g.x);
        let v3 = cross(g, gd) / g2;
        let v3_dot = cross(g, gdd) / g2 - 2.0 * g.dot(&gd) * cross(g, gd) / (g2 * g2);
        let (s, c) = phi.sin_cos();
        Ok(ReferenceSignals {
            t,
            p: d[0],
            p_dot: d[1],
            p_ddot: d[2],
            phi,
            v3,
            v3_dot,
            v1: c * d[1].x + s * d[1].y,
            v2: -s * d[1].x + c * d[1].y,
            f1: c * d[2].x + s * d[2].y,
            a,
        })
    }

    /// The same signals with `φ_r` shifted by a multiple of 2π to lie within π of `near`
    /// (continuous unwrapping when `near` is the previous sample's `φ_r`).
    pub fn unwrapped_near(mut self, near: f64) -> Self {
        self.phi = unwrap_near(self.phi, near);
        self
    }

    /// Feed-forward of model.md §6.2: `F_r = m F_1r + Xv1 v_1r + Ffr1 σ(v_1r)`,
    /// `τ_r = Nv3 v_3r + I0 v̇_3r + Ffr3 σ(v_3r)` (nN, nN·mm).
    pub fn feedforward(&self, plant: &Plant) -> GeneralizedForce {
        let (s1, _) = smooth_sign(self.v1, plant.v_eps);
        let (s3, _) = smooth_sign(self.v3, plant.w_eps);
        GeneralizedForce::new(
            plant.m * self.f1 + plant.xv1 * self.v1 + plant.ffr[0] * s1,
            plant.nv3 * self.v3 + plant.i0 * self.v3_dot + plant.ffr[2] * s3,
        )
    }
}

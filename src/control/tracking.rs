//! The tracking controller of model.md §6.5 (thesis §5.1 and Appendix A, corrected).
//!
//! One evaluation per frame, output held (ZOH) until the next; the yaw command is realised
//! for that hold ([`YawRealisation`]). With true-state feedback the
//! Lyapunov function `V = ½w² + ½‖z̃‖² + ½η²` satisfies `V̇ = −k1 w² − k2‖z̃‖² − k3 η²` as long
//! as the thrust is not clipped, so all errors end up GUUB in a ball set by ε1
//! (position error ≲ ε1/λ_r mm).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use super::law::DeltaFloor;
use super::law::{Law, delta_d};
use super::step::{advance, delta_after, evaluate};
use super::yaw::torque_for_yaw_rate;
use super::{ControlError, Reference};
use crate::model::{GeneralizedForce, Plant, State};

type V2 = Vector2<f64>;

/// Controller gains (model.md §6.6 defaults, tested at 30 Hz with true-state feedback).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackingGains {
    /// λ_r, 1/s: filtered error `r = p̃̇ + λ_r p̃` (the thesis's μ of eq. 6.1.2).
    pub lambda_r: f64,
    /// k1: gain on `w_aux`.
    pub k1: f64,
    /// k2: gain on `z`.
    pub k2: f64,
    /// k3: gain on the backstepping error η.
    pub k3: f64,
    /// γ0: initial excess of `δ_d` over ε1.
    pub gamma0: f64,
    /// γ1, 1/s: decay rate of `δ_d`.
    pub gamma1: f64,
    /// ε1: ultimate size of `‖z_d‖`; keep ≥ 0.2 at 30 Hz (model.md §6.6: ≤ 0.1 diverged).
    pub eps1: f64,
}

impl Default for TrackingGains {
    /// λ_r = 1, k1 = k2 = 1, k3 = 3, γ0 = 0.5, γ1 = 0.1, ε1 = 0.2 (model.md §6.6).
    fn default() -> Self {
        TrackingGains {
            lambda_r: 1.0,
            k1: 1.0,
            k2: 1.0,
            k3: 3.0,
            gamma0: 0.5,
            gamma1: 0.1,
            eps1: 0.2,
        }
    }
}

impl TrackingGains {
    /// All gains must be finite and strictly positive.
    pub fn validate(&self) -> Result<(), ControlError> {
        for (name, v) in [
            ("lambda_r", self.lambda_r),
            ("k1", self.k1),
            ("k2", self.k2),
            ("k3", self.k3),
            ("gamma0", self.gamma0),
            ("gamma1", self.gamma1),
            ("eps1", self.eps1),
        ] {
            positive(name, v)?;
        }
        Ok(())
    }
}

/// How the law's yaw acceleration `τ̄1` (model.md §6.5 step 6) becomes a torque that is
/// held for one frame.
///
/// The law is designed in continuous time: it wants `v̇3 = τ̄1` at every instant, and
/// thesis 5.1.5 realises that with `τ = Nv3 v3 + I0 τ̄1 (+ Ffr3 σ(v3))`. Under a zero-order
/// hold that torque does something else whenever the yaw mode is faster than the frame: the
/// yaw rate relaxes to `τ/Nv3` in `I0/Nv3` (14 ms for the default preset, ≈ 1 ms near zero
/// rate with friction) and then stays there, so over a 33 ms frame it changes by
/// `(I0/Nv3)(1 − e^{−Δt Nv3/I0}) τ̄1 ≈ 0.38 Δt τ̄1` instead of `Δt τ̄1` (friction-free; in the
/// default-preset figure-8 loop the measured ratio was 0.19 by least squares, median 0.24).
/// The backstepping loop on η then misses most of `u̇_d1 Δt` every frame, `w_aux` does not
/// converge (it stayed ≈ 0.1–0.5 even with true-state feedback), the `z_d` oscillator spins
/// up as δ_d shrinks (its rate grows like `w (k1 w + f)/δ²`) and, fed with estimates, the
/// loop lost tracking after ≈ 20–40 s in 8 of 8 seeds (see [`crate::sim::closed_loop`]).
/// With [`YawRealisation::ZeroOrderHold`] the ratio is 1.000 and all seeds stay bounded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YawRealisation {
    /// `τ = Nv3 v3 + I0 τ̄1 + Ffr3 σ(v3)`, thesis 5.1.5 as written (exact only in continuous
    /// time).
    Continuous,
    /// The constant torque that, held over the frame `Δt` passed to
    /// [`TrackingController::command`], takes the yaw rate from `v3` to `v3 + Δt τ̄1` under
    /// the plant's yaw row (friction included), i.e. the exact-discretisation (emulation)
    /// counterpart of the continuous inversion. Falls back to `Continuous` when `Δt = 0`.
    #[default]
    ZeroOrderHold,
}

/// A floor on δ_d that keeps the `z_d` oscillator slow enough for the sampled loop.
///
/// The oscillator turns at `Ω_z = (k1 w + f)(1 + w²)/δ² + w (k2 + δ̇/δ)`, which for large
/// errors (`|w| ≫ δ`) reaches tens of rad per 30 Hz frame: far beyond what a sampled loop
/// can follow, and the yaw rate it asks for, `≈ (1 + |w|)|k1 w + f|/δ`, exceeds what the
/// torque tubes can give. The limit makes δ_d a state,
/// `δ̇ = −γ1 (δ − ε1) + κ sp(ψ − δ)` with `ψ = √(|k1 w + f| (1 + w²)/Ω_max)` and `sp` a soft
/// plus: δ rises towards ψ when the errors are large and decays as in the thesis otherwise
/// (`κ = 0` is exactly `δ_d = γ0 e^{−γ1 t} + ε1`). The law keeps `‖z_d‖ = δ` and uses the
/// actual δ̇ (and δ̈ in `u̇_d1`), so the Lyapunov identity `V̇ = −k1 w² − k2‖z̃‖² − k3 η²`
/// still holds; only the ultimate bound is reached later after a large disturbance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OscillatorLimit {
    /// Ω_max, rad/s: the oscillator rate the floor aims to keep.
    pub omega_max: f64,
    /// κ, 1/s: how fast δ_d rises towards the floor.
    pub rise_rate: f64,
}

impl Default for OscillatorLimit {
    /// Ω_max = 20 rad/s (0.67 rad per 30 Hz frame; nominal figure-8 tracking at δ = ε1 = 0.2
    /// runs at |Ω_z| ≈ 10–12 rad/s, so the floor stays below ε1 there and the nominal runs are
    /// unchanged), κ = 50 s⁻¹ (δ reaches the floor within one or two frames). Chosen on the
    /// EKF off-reference start matrix of [`crate::sim::closed_loop`]: 47/48 tracked, against
    /// 46 for (Ω_max, κ) = (10, 30) and (15, 50), 44 for (20, 30) and (20, 100), 43 for
    /// (15, 30), 42 for (25, 50), and 17 without the limit.
    fn default() -> Self {
        OscillatorLimit {
            omega_max: 20.0,
            rise_rate: 50.0,
        }
    }
}

/// Tracking errors for logging.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TrackingErrors {
    /// The reference position p_r at this evaluation, mm.
    pub reference: [f64; 2],
    /// ‖p − p_r‖, mm.
    pub position: f64,
    /// φ − φ_r wrapped to (−π, π], rad (0 for `Hold`).
    pub heading: f64,
}

/// The controller's internal signals at one evaluation (model.md §6.3–6.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuxErrors {
    /// `w_aux` (the thesis's ω of eq. 6.1.5).
    pub w_aux: f64,
    /// `z = [φ̃, r_∥]` (rad, mm/s).
    pub z: [f64; 2],
    /// Oscillator state `z_d` at this evaluation (before the advance).
    pub z_d: [f64; 2],
    /// η = u_d1 − u1, rad/s.
    pub eta: f64,
    /// δ_d(t).
    pub delta_d: f64,
    /// Reference heading φ_r, continuously unwrapped over successive calls, rad.
    pub phi_r: f64,
    /// Drift `f` of model.md §6.4.
    pub drift: f64,
    /// `u̇_d1` from the directional derivative, rad/s².
    pub u_d1_dot: f64,
    /// Feed-forward (F_r, τ_r) of the reference (model.md §6.2), nN and nN·mm.
    pub feedforward: GeneralizedForce,
    /// τ̄1, the yaw acceleration the law asks for (model.md §6.5 step 6), rad/s².
    pub tau_bar1: f64,
    /// The continuous-time torque `Nv3 v3 + I0 τ̄1 + Ffr3 σ(v3)` (what
    /// [`YawRealisation::Continuous`] applies), nN·mm.
    pub torque_continuous: f64,
}

/// One control evaluation (internal units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    /// What to apply: thrust F ≥ 0 (nN) and torque (nN·mm).
    pub force: GeneralizedForce,
    /// The law's output before the forward-only clip.
    pub unclipped: GeneralizedForce,
    /// True when the law asked for negative thrust and got 0 (the GUUB proof then no
    /// longer applies to this frame).
    pub thrust_clipped: bool,
    /// Position and heading errors.
    pub errors: TrackingErrors,
    /// Internal signals; `None` for `Hold`.
    pub aux: Option<AuxErrors>,
}

/// The tracking controller (model.md §6.5). Stateful only in the oscillator `z_d` and the
/// unwrapping of `φ_r`; time is an argument.
#[derive(Debug, Clone)]
pub struct TrackingController {
    law: Law,
    yaw: YawRealisation,
    /// δ_d carried between frames when the oscillator limit is on (None before the first
    /// frame and with the plain schedule, where δ_d is a function of t).
    delta: Option<f64>,
    reference: Reference,
    z_d: V2,
    phi_r_prev: Option<f64>,
}

impl TrackingController {
    /// A controller for `plant` (internal units) tracking `reference`. Validates all three.
    /// The drift `f` is that of model.md §6.5 as written (see
    /// [`Self::with_sway_friction_in_drift`] for the alternative).
    pub fn new(
        plant: Plant,
        reference: Reference,
        gains: TrackingGains,
    ) -> Result<Self, ControlError> {
        validate_plant(&plant)?;
        gains.validate()?;
        reference.validate(&plant)?;
        let mut c = TrackingController {
            law: Law {
                plant,
                gains,
                sway_friction_in_drift: false,
                delta_floor: None,
            },
            yaw: YawRealisation::default(),
            delta: None,
            reference,
            z_d: V2::zeros(),
            phi_r_prev: None,
        };
        c.reset();
        Ok(c)
    }

    /// Whether the drift `f` uses `a v2 + Ffr2 σ(v2)/m` (on: makes the error dynamics of
    /// model.md §6.4 exact for a plant with sway friction) or `a v2` only (off, the default:
    /// §6.5 as written, sway friction left to the loop as a disturbance). No effect when
    /// `ffr[1] = 0`. On gives a smoother torque in the nominal figure-8 run but adds a gain
    /// `2 Ffr2/(m v_eps)` (≈ 1850 s⁻¹ for the default preset) on v2 inside `f`, which made the
    /// loop fragile to large initial errors and to φ̇ errors in our tests; keep it off unless
    /// v2 is known very precisely. With [`YawRealisation::ZeroOrderHold`] and the true v2 it
    /// lost tracking after ≈ 35 s in the figure-8 (f jumps by up to `2 Ffr2/m ≈ 37 mm/s²` when
    /// v2 breaks away from friction).
    pub fn with_sway_friction_in_drift(mut self, on: bool) -> Self {
        self.law.sway_friction_in_drift = on;
        self
    }

    /// How `τ̄1` becomes the held torque (default [`YawRealisation::ZeroOrderHold`]).
    pub fn with_yaw_realisation(mut self, yaw: YawRealisation) -> Self {
        self.yaw = yaw;
        self
    }

    /// Turns the oscillator limit on (`Some`) or off (`None`, the default: the thesis
    /// schedule `δ_d = γ0 e^{−γ1 t} + ε1`). Resets the controller.
    pub fn with_oscillator_limit(mut self, limit: Option<OscillatorLimit>) -> Self {
        self.law.delta_floor = limit.map(|l| DeltaFloor {
            omega_max: l.omega_max,
            rise_rate: l.rise_rate,
            smooth: 0.01,
        });
        self.reset();
        self
    }

    /// The yaw realisation in use.
    pub fn yaw_realisation(&self) -> YawRealisation {
        self.yaw
    }

    /// Restarts the oscillator (`z_d = [δ_d(0), 0]`, model.md §6.5 init) and the unwrapping.
    pub fn reset(&mut self) {
        self.z_d = V2::new(delta_d(&self.law.gains, 0.0).0, 0.0);
        self.delta = None;
        self.phi_r_prev = None;
    }

    /// Replaces the reference (validated) and resets; time restarts at the caller's t = 0.
    pub fn set_reference(&mut self, reference: Reference) -> Result<(), ControlError> {
        reference.validate(&self.law.plant)?;
        self.reference = reference;
        self.reset();
        Ok(())
    }

    /// The reference being tracked.
    pub fn reference(&self) -> &Reference {
        &self.reference
    }

    /// The gains.
    pub fn gains(&self) -> &TrackingGains {
        &self.law.gains
    }

    /// The plant model.
    pub fn plant(&self) -> &Plant {
        &self.law.plant
    }

    /// The oscillator state `z_d`.
    pub fn z_d(&self) -> [f64; 2] {
        [self.z_d.x, self.z_d.y]
    }

    /// Evaluates the law at trajectory time `t` (s, measured from the start of tracking:
    /// `δ_d` decays from t = 0) on the state `q_hat`, then advances `z_d` to `t + dt`.
    /// Errors (and leaves the state untouched) on non-finite inputs, an infeasible reference
    /// or a non-finite result.
    pub fn command(
        &mut self,
        t: f64,
        q_hat: &State,
        dt: f64,
    ) -> Result<ControlOutput, ControlError> {
        if !t.is_finite() {
            return Err(ControlError::NonFinite("t"));
        }
        if !(dt.is_finite() && dt >= 0.0) {
            return Err(ControlError::NegativeOrNonFinite("dt"));
        }
        if q_hat.iter().any(|v| !v.is_finite()) {
            return Err(ControlError::NonFinite("q_hat"));
        }
        if let Reference::Hold(h) = self.reference {
            let e = V2::new(q_hat[0] - h.point[0], q_hat[2] - h.point[1]);
            return Ok(ControlOutput {
                force: GeneralizedForce::default(),
                unclipped: GeneralizedForce::default(),
                thrust_clipped: false,
                errors: TrackingErrors {
                    reference: h.point,
                    position: e.norm(),
                    heading: 0.0,
                },
                aux: None,
            });
        }
        let g = self.law.gains;
        let eval = |delta: f64| {
            evaluate(
                &self.law,
                &self.reference,
                t,
                q_hat,
                self.z_d,
                delta,
                self.phi_r_prev,
            )
        };
        let ev = match (&self.law.delta_floor, self.delta) {
            (None, _) => eval(delta_d(&g, t).0)?,
            (Some(_), Some(delta)) => eval(delta)?,
            (Some(fl), None) => {
                // First frame: start at the schedule's δ_d(0) or at the floor, if higher.
                let ev = eval(g.gamma0 + g.eps1)?;
                let c = &ev.stage.core;
                let psi = fl.psi(g.k1, c.tr.w, c.f);
                if psi > c.delta { eval(psi)? } else { ev }
            }
        };
        let (st, sig, z_d) = (&ev.stage, &ev.sig, ev.z_d);
        let delta_next = match self.law.delta_floor {
            None => delta_d(&g, t + dt).0,
            Some(_) => delta_after(&self.law, st, st.core.delta, dt),
        };
        let z_next = advance(st, z_d, delta_next, dt);
        if !z_next.norm().is_finite() {
            return Err(ControlError::NonFiniteOutput("z_d"));
        }
        let f_cmd = st.force.max(0.0);
        let torque = match self.yaw {
            YawRealisation::ZeroOrderHold if dt > 0.0 => {
                let v3 = st.core.tr.v3;
                torque_for_yaw_rate(&self.law.plant, v3, v3 + dt * ev.tau_bar1, dt)
            }
            _ => ev.torque,
        };
        if !torque.is_finite() {
            return Err(ControlError::NonFiniteOutput("torque"));
        }
        self.z_d = z_next;
        if self.law.delta_floor.is_some() {
            self.delta = Some(delta_next);
        }
        self.phi_r_prev = Some(sig.phi);
        let c = &st.core;
        let eta = c.u_d[0] - (c.tr.v3 - sig.v3);
        Ok(ControlOutput {
            force: GeneralizedForce::new(f_cmd, torque),
            unclipped: GeneralizedForce::new(st.force, torque),
            thrust_clipped: st.force < 0.0,
            errors: TrackingErrors {
                reference: [q_hat[0] - c.tr.p_err[0], q_hat[2] - c.tr.p_err[1]],
                position: c.tr.p_err[0].hypot(c.tr.p_err[1]),
                heading: c.tr.z[0],
            },
            aux: Some(AuxErrors {
                w_aux: c.tr.w,
                z: c.tr.z,
                z_d: [z_d.x, z_d.y],
                eta,
                delta_d: c.delta,
                phi_r: sig.phi,
                drift: c.f,
                u_d1_dot: ev.u_d1_dot,
                feedforward: sig.feedforward(&self.law.plant),
                tau_bar1: ev.tau_bar1,
                torque_continuous: ev.torque,
            }),
        })
    }
}

fn positive(name: &'static str, v: f64) -> Result<(), ControlError> {
    if !v.is_finite() {
        Err(ControlError::NonFinite(name))
    } else if v <= 0.0 {
        Err(ControlError::NotPositive(name, v))
    } else {
        Ok(())
    }
}

/// Checks that the plant's parameters are in the controller's range (errors name `plant.<field>`).
pub(crate) fn validate_plant(p: &Plant) -> Result<(), ControlError> {
    for (name, v) in [
        ("plant.m", p.m),
        ("plant.i0", p.i0),
        ("plant.xv1", p.xv1),
        ("plant.yv2", p.yv2),
        ("plant.nv3", p.nv3),
        ("plant.v_eps", p.v_eps),
        ("plant.w_eps", p.w_eps),
    ] {
        positive(name, v)?;
    }
    if p.ffr.iter().any(|v| !(v.is_finite() && *v >= 0.0)) {
        return Err(ControlError::NegativeOrNonFinite("plant.ffr"));
    }
    Ok(())
}

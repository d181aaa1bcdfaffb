//! Propulsion: the bubble thrust law and the input switch (model.md §7.1–7.2).
//!
//! Thrust of one oscillating bubble (thesis eq. 3.2.10): `F = k_F (Amp·f)²`, `k_F = 0.8 ρ_w A`.
//! Everything that goes to the lab hardware is SI: amplitudes in **metres**, frequencies in
//! **Hz**, thrust per tube in **newtons**. Commands and the delivered generalised force are a
//! [`GeneralizedForce`] in internal units (nN, nN·mm), like the rest of the numeric core.
//!
//! The switch replaces the dimensionally inconsistent linear map of thesis eq. 3.2.8–3.2.9 by
//! the corrected allocation of model.md §7.2: forward tube `fwd` (cannot reverse), tube set
//! `ccw` (positive torque) and tube set `cw` (negative torque), each set a couple of `count`
//! tubes at lever arm `d`.

use serde::{Deserialize, Serialize};

use super::{GeneralizedForce, ModelError, Tube, TubeSet};
use crate::units;

/// Thrust of one tube oscillating with amplitude `amplitude_m` (m): `F = 0.8 ρ_w A (Amp f)²`
/// (thesis eq. 3.2.10), in newtons. The amplitude is a magnitude (its sign is irrelevant).
pub fn thrust(tube: &Tube, amplitude_m: f64) -> f64 {
    tube.thrust_coefficient() * (amplitude_m * tube.frequency).powi(2)
}

/// Inverse thrust law: the amplitude (m) that makes thrust `force_n` (N) with one tube,
/// `Amp = sqrt(max(F, 0)/k_F) / f` (model.md §7.1). Negative thrust maps to 0.
pub fn amplitude_for_thrust(tube: &Tube, force_n: f64) -> f64 {
    (force_n.max(0.0) / tube.thrust_coefficient()).sqrt() / tube.frequency
}

/// Bubble oscillation amplitude per tube set, metres (each tube of a set gets the same).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TubeAmplitudes {
    /// Forward tube, m.
    pub fwd: f64,
    /// Counter-clockwise torque set, m.
    pub ccw: f64,
    /// Clockwise torque set, m.
    pub cw: f64,
}

/// Drive frequency per tube set, Hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TubeFrequencies {
    /// Forward tube, Hz.
    pub fwd: f64,
    /// Counter-clockwise torque set, Hz.
    pub ccw: f64,
    /// Clockwise torque set, Hz.
    pub cw: f64,
}

/// The torque sign σ held by the switch (which torque set is selected).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TorqueSign {
    /// σ = +1: the counter-clockwise set is selected.
    #[default]
    Ccw,
    /// σ = −1: the clockwise set is selected.
    Cw,
}

/// Why the torque tubes are (or are not) driven in one allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TorqueGate {
    /// The selected set delivers the commanded torque (up to saturation).
    Active,
    /// `|τ| < torque_deadband`: both torque sets off.
    Deadband,
    /// τ has the sign opposite to σ but has not crossed `∓torque_hysteresis` yet: the
    /// selected set cannot push the other way, so both sets are off and σ is kept.
    Hysteresis,
}

/// What the allocation had to give up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SaturationFlags {
    /// The commanded thrust was negative; the forward tube cannot reverse, so it is off.
    pub thrust_clipped_negative: bool,
    /// The forward amplitude exceeded its maximum and was clipped.
    pub fwd: bool,
    /// The counter-clockwise amplitude exceeded its maximum and was clipped.
    pub ccw: bool,
    /// The clockwise amplitude exceeded its maximum and was clipped.
    pub cw: bool,
}

impl SaturationFlags {
    /// True when any amplitude was clipped or the thrust was negative.
    pub fn any(&self) -> bool {
        self.thrust_clipped_negative || self.fwd || self.ccw || self.cw
    }
}

/// Switch settings. Torque thresholds are in nN·mm (internal units, like the command).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SwitchConfig {
    /// τ_min, nN·mm: `|τ| < τ_min` switches both torque sets off.
    pub torque_deadband: f64,
    /// τ_h, nN·mm: σ flips to CW only when τ ≤ −τ_h and to CCW only when τ ≥ +τ_h.
    pub torque_hysteresis: f64,
    /// Largest admissible bubble amplitude, m, for every tube; `None` = each tube's radius.
    pub max_amplitude: Option<f64>,
}

impl Default for SwitchConfig {
    /// τ_min = 0.01 nN·mm and τ_h = 0.02 nN·mm (about 2–3 % of the figure-8 torques of
    /// model.md §6.2; a choice, not from the thesis); amplitude limit = tube radius (50 µm).
    fn default() -> Self {
        SwitchConfig {
            torque_deadband: 0.01,
            torque_hysteresis: 0.02,
            max_amplitude: None,
        }
    }
}

/// Result of one allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    /// Amplitudes to apply, m (always ≥ 0 and ≤ the configured maximum).
    pub amplitudes: TubeAmplitudes,
    /// Drive frequencies, Hz (a set with zero amplitude is off).
    pub frequencies: TubeFrequencies,
    /// Torque sign σ after this allocation.
    pub sign: TorqueSign,
    /// Whether the torque sets are driven, and if not, why.
    pub torque_gate: TorqueGate,
    /// Clipping that happened.
    pub saturated: SaturationFlags,
    /// A command component was NaN or infinite; it was treated as 0 (tubes off).
    pub non_finite_command: bool,
    /// What the amplitudes actually produce (forward map), nN and nN·mm.
    pub delivered: GeneralizedForce,
}

/// The stateful input switch (corrected thesis eq. 3.2.8–3.2.9, model.md §7.2).
#[derive(Debug, Clone)]
pub struct InputSwitch {
    tubes: TubeSet,
    config: SwitchConfig,
    sign: TorqueSign,
}

impl InputSwitch {
    /// A switch for `tubes`, starting with σ = CCW. Checks tubes and thresholds.
    pub fn new(tubes: TubeSet, config: SwitchConfig) -> Result<Self, ModelError> {
        for (name, t) in [("fwd", tubes.fwd), ("ccw", tubes.ccw), ("cw", tubes.cw)] {
            positive(name, t.diameter)?;
            positive(name, t.frequency)?;
            if t.count == 0 {
                return Err(ModelError::NotPositive(name, 0.0));
            }
        }
        positive("ccw.lever_arm", tubes.ccw.lever_arm)?;
        positive("cw.lever_arm", tubes.cw.lever_arm)?;
        for (name, v) in [
            ("torque_deadband", config.torque_deadband),
            ("torque_hysteresis", config.torque_hysteresis),
        ] {
            if !v.is_finite() {
                return Err(ModelError::NonFinite(name));
            }
            if v < 0.0 {
                return Err(ModelError::Negative(name, v));
            }
        }
        if let Some(a) = config.max_amplitude {
            positive("max_amplitude", a)?;
        }
        Ok(InputSwitch {
            tubes,
            config,
            sign: TorqueSign::Ccw,
        })
    }

    /// The current torque sign σ.
    pub fn sign(&self) -> TorqueSign {
        self.sign
    }

    /// The tubes this switch drives.
    pub fn tubes(&self) -> &TubeSet {
        &self.tubes
    }

    /// The settings.
    pub fn config(&self) -> &SwitchConfig {
        &self.config
    }

    /// Resets σ to CCW (e.g. when a run restarts).
    pub fn reset(&mut self) {
        self.sign = TorqueSign::Ccw;
    }

    /// Commanded (F, τ) in nN, nN·mm → non-negative amplitudes (model.md §7.2):
    /// `F_fwd = max(F, 0)`, σ = sgn_h(τ), `F_ccw = ((1+σ)/2)|τ|/(n d)`,
    /// `F_cw = ((1−σ)/2)|τ|/(n d)`, each through the inverse thrust law, then clipped.
    pub fn allocate(&mut self, cmd: GeneralizedForce) -> Allocation {
        let non_finite_command = !(cmd.force.is_finite() && cmd.torque.is_finite());
        let force = if cmd.force.is_finite() {
            cmd.force
        } else {
            0.0
        };
        let torque = if cmd.torque.is_finite() {
            cmd.torque
        } else {
            0.0
        };

        // Schmitt trigger on the torque sign.
        let h = self.config.torque_hysteresis;
        if torque >= h && torque > 0.0 {
            self.sign = TorqueSign::Ccw;
        } else if torque <= -h && torque < 0.0 {
            self.sign = TorqueSign::Cw;
        }
        let agrees = match self.sign {
            TorqueSign::Ccw => torque > 0.0,
            TorqueSign::Cw => torque < 0.0,
        };
        let torque_gate = if torque.abs() < self.config.torque_deadband || torque == 0.0 {
            TorqueGate::Deadband
        } else if !agrees {
            TorqueGate::Hysteresis
        } else {
            TorqueGate::Active
        };

        let t = &self.tubes;
        let mut saturated = SaturationFlags {
            thrust_clipped_negative: force < 0.0,
            ..SaturationFlags::default()
        };
        let f_fwd = force.max(0.0) / units::FORCE; // N
        let tau = torque.abs() / units::TORQUE; // N·m
        let (f_ccw, f_cw) = match (torque_gate, self.sign) {
            (TorqueGate::Active, TorqueSign::Ccw) => (tau / couple_arm(&t.ccw), 0.0),
            (TorqueGate::Active, TorqueSign::Cw) => (0.0, tau / couple_arm(&t.cw)),
            _ => (0.0, 0.0),
        };
        let amplitudes = TubeAmplitudes {
            fwd: self.clip(
                &t.fwd,
                amplitude_for_thrust(&t.fwd, f_fwd),
                &mut saturated.fwd,
            ),
            ccw: self.clip(
                &t.ccw,
                amplitude_for_thrust(&t.ccw, f_ccw),
                &mut saturated.ccw,
            ),
            cw: self.clip(&t.cw, amplitude_for_thrust(&t.cw, f_cw), &mut saturated.cw),
        };
        Allocation {
            amplitudes,
            frequencies: TubeFrequencies {
                fwd: t.fwd.frequency,
                ccw: t.ccw.frequency,
                cw: t.cw.frequency,
            },
            sign: self.sign,
            torque_gate,
            saturated,
            non_finite_command,
            delivered: Self::forward(t, &amplitudes),
        }
    }

    /// Forward map amplitudes (m) → (F nN, τ nN·mm):
    /// `[F; τ] = [[1, 0, 0], [0, n d, −n d]] · [F_fwd; F_ccw; F_cw]` (model.md §7.2).
    pub fn forward(tubes: &TubeSet, amplitudes: &TubeAmplitudes) -> GeneralizedForce {
        let f_fwd = thrust(&tubes.fwd, amplitudes.fwd);
        let f_ccw = thrust(&tubes.ccw, amplitudes.ccw);
        let f_cw = thrust(&tubes.cw, amplitudes.cw);
        let tau = couple_arm(&tubes.ccw) * f_ccw - couple_arm(&tubes.cw) * f_cw;
        GeneralizedForce::from_si(f_fwd, tau)
    }

    fn max_amplitude(&self, tube: &Tube) -> f64 {
        self.config.max_amplitude.unwrap_or(tube.diameter / 2.0)
    }

    fn clip(&self, tube: &Tube, amp: f64, flag: &mut bool) -> f64 {
        let max = self.max_amplitude(tube);
        if amp > max {
            *flag = true;
            max
        } else {
            amp
        }
    }
}

/// n·d of a torque set: its torque per newton of thrust per tube, m.
fn couple_arm(tube: &Tube) -> f64 {
    tube.count as f64 * tube.lever_arm
}

fn positive(name: &'static str, v: f64) -> Result<(), ModelError> {
    if !v.is_finite() {
        Err(ModelError::NonFinite(name))
    } else if v <= 0.0 {
        Err(ModelError::NotPositive(name, v))
    } else {
        Ok(())
    }
}

#[cfg(test)]
#[path = "propulsion_tests.rs"]
mod tests;

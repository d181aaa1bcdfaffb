//! The command a session issues each frame and the per-session control loop.
//!
//! The tracking controller and the input switch live in `microswim::control` and
//! `microswim::model::propulsion` (branch `control`). Until they are merged, a session has no
//! controller ([`ControlLoop`] is uninhabited, so `Option<ControlLoop>` is always `None`) and
//! issues the idle command: every tube off. The types below mirror the propulsion module's
//! (same names and meaning) so that wiring the controller replaces them with re-exports.

use crate::estimate::AppliedInput;
use crate::model::{Tube, TubeSet};

/// Bubble oscillation amplitude per tube set, m.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TubeAmplitudes {
    /// Forward tube, m.
    pub fwd: f64,
    /// Counter-clockwise torque set, m.
    pub ccw: f64,
    /// Clockwise torque set, m.
    pub cw: f64,
}

/// Drive frequency per tube set, Hz.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TubeFrequencies {
    /// Forward tube, Hz.
    pub fwd: f64,
    /// Counter-clockwise torque set, Hz.
    pub ccw: f64,
    /// Clockwise torque set, Hz.
    pub cw: f64,
}

/// The torque sign held by the input switch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TorqueSign {
    /// Counter-clockwise set selected.
    #[default]
    Ccw,
    /// Clockwise set selected.
    Cw,
}

/// Whether the torque sets are driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TorqueGate {
    /// The selected set delivers the commanded torque.
    Active,
    /// |τ| below the deadband: both sets off.
    #[default]
    Deadband,
    /// τ opposes the held sign but has not crossed the hysteresis threshold.
    Hysteresis,
}

/// What the allocation had to give up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SaturationFlags {
    /// Negative thrust was commanded (the forward tube cannot reverse).
    pub thrust_clipped_negative: bool,
    /// Forward amplitude clipped.
    pub fwd: bool,
    /// Counter-clockwise amplitude clipped.
    pub ccw: bool,
    /// Clockwise amplitude clipped.
    pub cw: bool,
}

/// Who produced a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandSource {
    /// No controller configured: every tube off.
    None,
    /// The session's tracking controller.
    Controller,
}

/// The command issued after a frame; what the hardware should apply until the next frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Producer.
    pub source: CommandSource,
    /// Generalised force the amplitudes deliver (SI: N, N·m); assumed applied over the next
    /// interval when the next frame carries no `applied`.
    pub delivered: AppliedInput,
    /// Torque sign.
    pub sign: TorqueSign,
    /// Torque gate.
    pub torque_gate: TorqueGate,
    /// Amplitudes, m.
    pub amplitudes: TubeAmplitudes,
    /// Frequencies, Hz.
    pub frequencies: TubeFrequencies,
    /// Saturation.
    pub saturated: SaturationFlags,
}

impl Command {
    /// Every tube off.
    pub fn idle(tubes: &TubeSet) -> Self {
        Command {
            source: CommandSource::None,
            delivered: AppliedInput::default(),
            sign: TorqueSign::Ccw,
            torque_gate: TorqueGate::Deadband,
            amplitudes: TubeAmplitudes::default(),
            frequencies: TubeFrequencies {
                fwd: tubes.fwd.frequency,
                ccw: tubes.ccw.frequency,
                cw: tubes.cw.frequency,
            },
            saturated: SaturationFlags::default(),
        }
    }
}

/// Configuration of a session's controller (uninhabited until `microswim::control` lands).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ControllerSpec {}

/// A session's controller and input switch (uninhabited until `microswim::control` lands).
#[derive(Debug, Clone)]
pub enum ControlLoop {}

/// Forward map amplitudes (m) → generalised force (SI), thesis eq. 3.2.10 with the corrected
/// allocation of model.md §7.2: `F = k_F (A f)²` per tube, `τ = n d (F_ccw − F_cw)`.
pub fn delivered(tubes: &TubeSet, a: &TubeAmplitudes) -> AppliedInput {
    fn thrust(t: &Tube, amp: f64) -> f64 {
        t.thrust_coefficient() * (amp * t.frequency).powi(2)
    }
    let arm = |t: &Tube| f64::from(t.count) * t.lever_arm;
    AppliedInput {
        force: thrust(&tubes.fwd, a.fwd),
        torque: arm(&tubes.ccw) * thrust(&tubes.ccw, a.ccw)
            - arm(&tubes.cw) * thrust(&tubes.cw, a.cw),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_map_matches_the_thrust_law() {
        let tubes = TubeSet::default();
        let a = TubeAmplitudes {
            fwd: 10e-6,
            ccw: 5e-6,
            cw: 0.0,
        };
        let u = delivered(&tubes, &a);
        let kf = tubes.fwd.thrust_coefficient();
        approx::assert_relative_eq!(u.force, kf * (10e-6 * 5300.0f64).powi(2));
        let f_ccw = tubes.ccw.thrust_coefficient() * (5e-6 * 8300.0f64).powi(2);
        approx::assert_relative_eq!(u.torque, 2.0 * 3.5e-4 * f_ccw);
        assert_eq!(delivered(&tubes, &TubeAmplitudes::default()).force, 0.0);
    }
}

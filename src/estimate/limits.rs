//! Physical plausibility: the bounds a session checks every input against, so that a value no
//! swimmer in this tank can have never reaches the estimator (thesis §3.2 tubes; the 7.29 mm
//! ultrasound field of view of model.md §6.2).
//!
//! * The initial state must lie in the workspace, with speeds and yaw rate below their
//!   maxima: refused otherwise ([`Implausible`], naming the field).
//! * A frame's applied force, torque or amplitudes beyond what the tubes can produce are
//!   refused. The defaults derive from the propulsion model: the largest thrust of the
//!   forward tube (and the largest couple of a torque set) at the amplitude limit, times
//!   [`DERIVED_MARGIN`] (calibration can be off by that much).
//! * A position reading outside the workspace (or a velocity reading beyond the maximum
//!   speed) is not fused: it is gated like a lost reading and reported, the frame's time and
//!   input still count.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::Measurement;
use crate::model::params::TubeSet;
use crate::model::propulsion::thrust;

/// Side of the ultrasound field of view, m (origin at its corner).
pub const FIELD_OF_VIEW: f64 = 7.29e-3;
/// Margin around the field of view in the default workspace, m.
pub const WORKSPACE_MARGIN: f64 = 2e-3;
/// Factor on the derived force and torque maxima. Calibration can be off by a factor of a few,
/// and the thesis preset's golden run applies torques up to 3.9× the couple its tubes make at
/// their amplitude limit (its inputs are the thesis's, not the tube model's); 10× keeps those
/// and still refuses the 10⁵× of a unit slip (1e-3 N for 1e-8 N).
pub const DERIVED_MARGIN: f64 = 10.0;

/// Bounds of a session (SI). Unset maxima derive from the swimmer's tubes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicalLimits {
    /// [min, max] of x, m (default: the 7.29 mm field of view with 2 mm on each side).
    #[schema(min_items = 2, max_items = 2)]
    pub x_range: [f64; 2],
    /// [min, max] of y, m.
    #[schema(min_items = 2, max_items = 2)]
    pub y_range: [f64; 2],
    /// Largest speed, m/s (default 0.05, about 100× the swimmer's fastest).
    #[schema(exclusive_minimum = 0.0)]
    pub max_speed: f64,
    /// Largest yaw rate, rad/s (default 50).
    #[schema(exclusive_minimum = 0.0)]
    pub max_rate: f64,
    /// Largest applied force, N (default: [`DERIVED_MARGIN`] × the forward tube's thrust at
    /// its amplitude limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub max_force: Option<f64>,
    /// Largest applied |torque|, N·m (default: [`DERIVED_MARGIN`] × the larger torque set's
    /// couple at its amplitude limit).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub max_torque: Option<f64>,
    /// Largest applied amplitude, m (default: the input switch's limit, else each tube's
    /// radius).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(exclusive_minimum = 0.0)]
    pub max_amplitude: Option<f64>,
}

impl Default for PhysicalLimits {
    fn default() -> Self {
        let lo = -WORKSPACE_MARGIN;
        let hi = FIELD_OF_VIEW + WORKSPACE_MARGIN;
        PhysicalLimits {
            x_range: [lo, hi],
            y_range: [lo, hi],
            max_speed: 0.05,
            max_rate: 50.0,
            max_force: None,
            max_torque: None,
            max_amplitude: None,
        }
    }
}

/// A value outside its physical bound. Nothing changed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("{field} = {} is outside the physical bound {}", Sig(*value), Bound(*bound))]
pub struct Implausible {
    /// The offending field (`initial.x`, `applied.force`, …).
    pub field: &'static str,
    /// Its value.
    pub value: f64,
    /// The admissible interval.
    pub bound: [f64; 2],
}

/// A limit that cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("limits.{field}: {why}")]
pub struct LimitsError {
    /// The field under `limits`.
    pub field: &'static str,
    /// What is wrong.
    pub why: &'static str,
}

/// The bounds in force, every maximum resolved.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Limits {
    x: [f64; 2],
    y: [f64; 2],
    speed: f64,
    rate: f64,
    force: f64,
    torque: f64,
    amplitude: [f64; 3],
}

/// Which readings of a frame were gated as implausible.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Gated {
    /// x (and ẋ) outside the workspace.
    pub x: bool,
    /// y (and ẏ) outside the workspace.
    pub y: bool,
    /// A velocity reading beyond the maximum speed.
    pub velocity: bool,
}

impl Gated {
    /// True when anything was gated.
    pub fn any(&self) -> bool {
        self.x || self.y || self.velocity
    }
}

impl PhysicalLimits {
    /// Checks the settings and resolves the derived maxima for `tubes` with the input
    /// switch's amplitude limit `switch_max` (m).
    pub fn resolve(&self, tubes: &TubeSet, switch_max: Option<f64>) -> Result<Limits, LimitsError> {
        let err = |field, why| LimitsError { field, why };
        for (field, r) in [("x_range", self.x_range), ("y_range", self.y_range)] {
            if !(r[0].is_finite() && r[1].is_finite() && r[0] < r[1]) {
                return Err(err(field, "needs finite [min, max] with min < max"));
            }
        }
        let positive = |field, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(err(field, "must be a positive finite number"))
            }
        };
        let amp_of = |diameter: f64| self.max_amplitude.or(switch_max).unwrap_or(diameter / 2.0);
        let amplitude = [
            amp_of(tubes.fwd.diameter),
            amp_of(tubes.ccw.diameter),
            amp_of(tubes.cw.diameter),
        ];
        for a in amplitude {
            positive("max_amplitude", a)?;
        }
        let derived_force = DERIVED_MARGIN * thrust(&tubes.fwd, amplitude[0]);
        let couple =
            |t: &crate::model::params::Tube, a| t.count as f64 * t.lever_arm * thrust(t, a);
        let derived_torque =
            DERIVED_MARGIN * couple(&tubes.ccw, amplitude[1]).max(couple(&tubes.cw, amplitude[2]));
        Ok(Limits {
            x: self.x_range,
            y: self.y_range,
            speed: positive("max_speed", self.max_speed)?,
            rate: positive("max_rate", self.max_rate)?,
            force: positive("max_force", self.max_force.unwrap_or(derived_force))?,
            torque: positive("max_torque", self.max_torque.unwrap_or(derived_torque))?,
            amplitude,
        })
    }
}

impl Limits {
    /// Largest applied force, N.
    pub fn max_force(&self) -> f64 {
        self.force
    }

    /// Largest applied |torque|, N·m.
    pub fn max_torque(&self) -> f64 {
        self.torque
    }

    /// Checks an initial state (positions and rates; `phi` is any finite angle).
    pub fn check_initial(
        &self,
        x: f64,
        y: f64,
        vx: f64,
        vy: f64,
        omega: f64,
    ) -> Result<(), Implausible> {
        within("initial.x", x, self.x)?;
        within("initial.y", y, self.y)?;
        within("initial.vx", vx, [-self.speed, self.speed])?;
        within("initial.vy", vy, [-self.speed, self.speed])?;
        within("initial.omega", omega, [-self.rate, self.rate])
    }

    /// Checks an applied generalised force (N, N·m). Thrust is bounded on both sides: the
    /// estimator is told what acted, and a negative thrust of the same size is as impossible.
    pub fn check_force(&self, force: f64, torque: f64) -> Result<(), Implausible> {
        within("applied.force", force, [-self.force, self.force])?;
        within("applied.torque", torque, [-self.torque, self.torque])
    }

    /// Checks applied amplitudes (m), fwd, ccw, cw.
    pub fn check_amplitudes(&self, a: [f64; 3]) -> Result<(), Implausible> {
        const FIELDS: [&str; 3] = [
            "applied.amplitudes.fwd",
            "applied.amplitudes.ccw",
            "applied.amplitudes.cw",
        ];
        for i in 0..3 {
            // The switch clips at exactly the limit: allow rounding of a client's copy.
            within(FIELDS[i], a[i], [0.0, self.amplitude[i] * (1.0 + 1e-9)])?;
        }
        Ok(())
    }

    /// The readings of `z` the estimator may fuse, and which were dropped as implausible
    /// (live steps and every replay go through this one rule): a position outside the
    /// workspace drops that axis (position and velocity), a velocity beyond the maximum
    /// speed drops that velocity.
    pub fn admit(&self, mut z: Measurement) -> (Measurement, Gated) {
        let out = |v: Option<f64>, r: [f64; 2]| v.is_some_and(|v| !(r[0] <= v && v <= r[1]));
        let fast = |v: Option<f64>| v.is_some_and(|v| v.is_nan() || v.abs() > self.speed);
        let gated = Gated {
            x: out(z.x, self.x),
            y: out(z.y, self.y),
            velocity: fast(z.vx) || fast(z.vy),
        };
        if gated.x || fast(z.vx) {
            z.vx = None;
        }
        if gated.y || fast(z.vy) {
            z.vy = None;
        }
        if gated.x {
            z.x = None;
        }
        if gated.y {
            z.y = None;
        }
        (z, gated)
    }
}

fn within(field: &'static str, value: f64, bound: [f64; 2]) -> Result<(), Implausible> {
    if bound[0] <= value && value <= bound[1] {
        Ok(())
    } else {
        Err(Implausible {
            field,
            value,
            bound,
        })
    }
}

/// A number printed with 4 significant digits (`1.000e6`, `0.003645`): problem messages stay
/// readable whatever the client sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sig(pub f64);

impl std::fmt::Display for Sig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.0;
        if v == 0.0 || !v.is_finite() {
            return write!(f, "{v}");
        }
        let mag = v.abs().log10().floor();
        if (-3.0..6.0).contains(&mag) {
            let decimals = (3.0 - mag).max(0.0) as usize;
            let s = format!("{v:.decimals$}");
            let s = if s.contains('.') {
                s.trim_end_matches('0').trim_end_matches('.').to_string()
            } else {
                s
            };
            f.write_str(&s)
        } else {
            write!(f, "{v:.3e}")
        }
    }
}

/// A number printed exactly (shortest round-trip form), in exponent form when very large or
/// small: `12.433333333333334`, `1e300` (not three hundred digits), `2.5e-7`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Num(pub f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a == 0.0 || !a.is_finite() || (1e-4..1e9).contains(&a) {
            write!(f, "{}", self.0)
        } else {
            write!(f, "{:e}", self.0)
        }
    }
}

struct Bound([f64; 2]);

impl std::fmt::Display for Bound {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{}, {}]", Sig(self.0[0]), Sig(self.0[1]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::SwimmerParams;

    fn limits() -> Limits {
        PhysicalLimits::default()
            .resolve(&SwimmerParams::default_preset().tubes, None)
            .unwrap()
    }

    #[test]
    fn derived_maxima_follow_the_tubes() {
        let tubes = SwimmerParams::default_preset().tubes;
        let l = limits();
        // The forward tube at its radius, times the margin.
        let f = thrust(&tubes.fwd, tubes.fwd.diameter / 2.0);
        assert!((l.max_force() - DERIVED_MARGIN * f).abs() <= 1e-12 * f);
        // A smaller switch limit lowers them by the square of the amplitude ratio.
        let half = PhysicalLimits::default()
            .resolve(&tubes, Some(tubes.fwd.diameter / 4.0))
            .unwrap();
        assert!((half.max_force() - l.max_force() / 4.0).abs() <= 1e-9 * l.max_force());
        assert!(l.max_torque() > 0.0);
        // A unit slip (1e-3 N) is far beyond.
        assert!(l.check_force(1e-3, 0.0).is_err());
        assert!(l.max_force() < 1e-5, "{}", l.max_force());
        assert!(
            l.check_force(0.5 * l.max_force(), -0.5 * l.max_torque())
                .is_ok()
        );
        assert_eq!(
            l.check_force(0.0, 2.0 * l.max_torque()).unwrap_err().field,
            "applied.torque"
        );
    }

    #[test]
    fn initial_states_and_readings() {
        let l = limits();
        assert!(l.check_initial(3.6e-3, 1.7e-3, 0.0, 0.0, 0.0).is_ok());
        let e = l.check_initial(1e308, 0.0, 0.0, 0.0, 0.0).unwrap_err();
        assert_eq!(e.field, "initial.x");
        assert_eq!(
            e.to_string(),
            "initial.x = 1.000e308 is outside the physical bound [-0.002, 0.00929]"
        );
        assert_eq!(
            l.check_initial(0.0, 0.0, 0.0, 0.0, 51.0).unwrap_err().field,
            "initial.omega"
        );
        let z = |x, y, vx, vy| Measurement { x, y, vx, vy };
        let (kept, g) = l.admit(z(Some(0.5), Some(3e-3), None, Some(1.0)));
        assert_eq!(kept, z(None, Some(3e-3), None, None));
        assert_eq!(
            g,
            Gated {
                x: true,
                y: false,
                velocity: true
            }
        );
        let ok = z(Some(3e-3), None, Some(1e-4), None);
        assert_eq!(l.admit(ok), (ok, Gated::default()));
        assert!(l.check_amplitudes([50e-6, 0.0, 50e-6]).is_ok());
        assert_eq!(
            l.check_amplitudes([0.0, 60e-6, 0.0]).unwrap_err().field,
            "applied.amplitudes.ccw"
        );
    }

    /// Every golden run (an independent simulator's) is plausible under the default limits of
    /// its own parameters: inputs within the maxima, readings inside the workspace.
    #[test]
    fn golden_runs_fit_the_default_limits() {
        let dir = crate::data::golden_dir();
        let mut runs = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if !path.to_string_lossy().ends_with(".ultrasound.csv") {
                continue;
            }
            let text = std::fs::read_to_string(&path).unwrap();
            let run = crate::data::UltrasoundRun::parse(&text).unwrap();
            let l = PhysicalLimits::default()
                .resolve(&run.header.params().tubes, None)
                .unwrap();
            for r in &run.frames {
                l.check_force(r.force, r.torque)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let z = Measurement {
                    x: r.x,
                    y: r.y,
                    vx: r.vx,
                    vy: r.vy,
                };
                assert!(!l.admit(z).1.any(), "{}: t = {}", path.display(), r.t);
            }
            runs += 1;
        }
        assert!(runs >= 3, "{runs} runs in {}", dir.display());
    }

    #[test]
    fn bad_limits_are_refused() {
        let tubes = SwimmerParams::default_preset().tubes;
        let bad = PhysicalLimits {
            x_range: [1.0, 0.0],
            ..PhysicalLimits::default()
        };
        assert_eq!(bad.resolve(&tubes, None).unwrap_err().field, "x_range");
        let bad = PhysicalLimits {
            max_force: Some(-1.0),
            ..PhysicalLimits::default()
        };
        assert_eq!(bad.resolve(&tubes, None).unwrap_err().field, "max_force");
    }

    #[test]
    fn numbers_print_with_four_digits() {
        assert_eq!(Sig(1e6).to_string(), "1.000e6");
        assert_eq!(Sig(0.0036451234).to_string(), "0.003645");
        assert_eq!(Sig(-2.5).to_string(), "-2.5");
        assert_eq!(Sig(123.456).to_string(), "123.5");
        assert_eq!(Sig(1e-9).to_string(), "1.000e-9");
        assert_eq!(Sig(0.0).to_string(), "0");
        assert_eq!(Num(12.433333333333334).to_string(), "12.433333333333334");
        assert_eq!(Num(1e300).to_string(), "1e300");
        assert_eq!(Num(-2.5e-7).to_string(), "-2.5e-7");
    }
}

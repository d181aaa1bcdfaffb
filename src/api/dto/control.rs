//! Wire types of a session's controller (SI) and of the robust wrapper, with validation.
//!
//! The reference is given in metres; the core's controller works in millimetres, so
//! positions are scaled by 1e3 on the way in and back on the way out. Gains are the
//! dimensionless/1/s gains of model.md §6.6 as the core takes them. Switch torque thresholds
//! are in N·m on the wire (nN·mm inside). Every default is the closed-loop setting validated
//! in `sim::closed_loop` (`ClosedLoop::figure8`: λ_r = 2, γ1 = 0.3, zero-order-hold yaw
//! realisation, oscillator limit on, 6 µm amplitude limit).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::api::problem::{ApiError, ProblemType};
use crate::control::{
    Circle, Figure8, Hold, OscillatorLimit, Reference, TrackingGains, YawRealisation,
};
use crate::model::SwimmerParams;
use crate::model::propulsion::SwitchConfig;
use crate::session::command::{ControlLoop, ControllerSpec};
use crate::units::{LENGTH, TORQUE};

/// Reference trajectory kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ReferenceKind {
    /// `x = cx + ax sin(Ωt)`, `y = cy + ay sin(2Ωt)` (default).
    #[default]
    Figure8,
    /// `p = c + R [cos(ωt + phase), sin(ωt + phase)]`.
    Circle,
    /// All tubes off; the swimmer coasts to rest (errors measured from `point`).
    Hold,
}

/// A reference trajectory (SI). Members not used by `kind` must be absent; missing ones
/// take the defaults of that kind (figure-8: 2.5 × 1.5 mm, Ω = 2π/40 rad/s; circle: R = 2 mm,
/// ω = 0.25 rad/s, phase −π/2; both centred in the 7.29 mm field of view).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceDto {
    /// Kind.
    pub kind: ReferenceKind,
    /// Centre [x, y], m (figure-8, circle).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(min_items = 2, max_items = 2)]
    pub center: Option<[f64; 2]>,
    /// x amplitude, m (figure-8).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ax: Option<f64>,
    /// y amplitude, m (figure-8).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ay: Option<f64>,
    /// Ω (figure-8) or ω (circle; sign = direction), rad/s.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub omega: Option<f64>,
    /// Radius, m (circle).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
    /// Phase at t = 0, rad (circle).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub phase: Option<f64>,
    /// Point the errors are measured from [x, y], m (hold).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(min_items = 2, max_items = 2)]
    pub point: Option<[f64; 2]>,
}

/// Controller gains (model.md §6.6 with λ_r = 2, γ1 = 0.3 as validated; all positive).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GainsDto {
    /// λ_r, 1/s (default 2).
    #[schema(exclusive_minimum = 0.0)]
    pub lambda_r: f64,
    /// k1 (default 1).
    #[schema(exclusive_minimum = 0.0)]
    pub k1: f64,
    /// k2 (default 1).
    #[schema(exclusive_minimum = 0.0)]
    pub k2: f64,
    /// k3 (default 3).
    #[schema(exclusive_minimum = 0.0)]
    pub k3: f64,
    /// γ0 (default 0.5).
    #[schema(exclusive_minimum = 0.0)]
    pub gamma0: f64,
    /// γ1, 1/s (default 0.3).
    #[schema(exclusive_minimum = 0.0)]
    pub gamma1: f64,
    /// ε1 (default 0.2; keep ≥ 0.2 at 30 Hz).
    #[schema(exclusive_minimum = 0.0)]
    pub eps1: f64,
}

impl Default for GainsDto {
    fn default() -> Self {
        let g = crate::sim::closed_loop::FIGURE8_GAINS;
        GainsDto {
            lambda_r: g.lambda_r,
            k1: g.k1,
            k2: g.k2,
            k3: g.k3,
            gamma0: g.gamma0,
            gamma1: g.gamma1,
            eps1: g.eps1,
        }
    }
}

/// Input switch settings (SI; absent values take the defaults exactly).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SwitchDto {
    /// |τ| below this switches both torque sets off, N·m (default 1e-14).
    pub torque_deadband: Option<f64>,
    /// The held torque sign flips only beyond ±this, N·m (default 2e-14).
    pub torque_hysteresis: Option<f64>,
    /// Largest bubble amplitude of every tube, m (default 6e-6; the tube radius, 5e-5, is
    /// the physical ceiling).
    pub max_amplitude: Option<f64>,
}

/// How the law's yaw acceleration becomes the torque held over a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum YawDto {
    /// The constant torque that achieves the asked yaw-rate change over the frame (default).
    #[default]
    ZeroOrderHold,
    /// `τ = Nv3 v3 + I0 τ̄1 + Ffr3 σ(v3)` (thesis 5.1.5; exact only in continuous time).
    Continuous,
}

/// The floor on δ_d that keeps the oscillator slow enough for a 30 Hz loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct OscillatorLimitDto {
    /// Ω_max, rad/s (default 20).
    #[schema(exclusive_minimum = 0.0)]
    pub omega_max: f64,
    /// κ, 1/s (default 50).
    #[schema(exclusive_minimum = 0.0)]
    pub rise_rate: f64,
}

impl Default for OscillatorLimitDto {
    fn default() -> Self {
        let o = OscillatorLimit::default();
        OscillatorLimitDto {
            omega_max: o.omega_max,
            rise_rate: o.rise_rate,
        }
    }
}

/// A tracking controller: reference, gains, yaw realisation, oscillator limit, input switch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerDto {
    /// Reference trajectory (default figure-8).
    pub reference: ReferenceDto,
    /// Gains.
    pub gains: GainsDto,
    /// Yaw realisation.
    pub yaw: YawDto,
    /// Oscillator limit (default on; `false` turns it off: the thesis schedule of δ_d).
    pub oscillator_limit: OscillatorSetting,
    /// Input switch.
    pub switch: SwitchDto,
    /// Safety watchdog, s (default 0.5): when no frame arrives for this long the command goes
    /// to all tubes off (`source: "watchdog"`; pushed to an attached stream as an `op:
    /// "command"` message) until the next frame.
    #[schema(exclusive_minimum = 0.0, maximum = 3600.0)]
    pub watchdog_secs: f64,
}

impl Default for ControllerDto {
    fn default() -> Self {
        ControllerDto {
            reference: ReferenceDto::default(),
            gains: GainsDto::default(),
            yaw: YawDto::default(),
            oscillator_limit: OscillatorSetting::On(OscillatorLimitDto::default()),
            switch: SwitchDto::default(),
            watchdog_secs: crate::session::command::DEFAULT_WATCHDOG_SECS,
        }
    }
}

/// `false` (off) or the limit's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
pub enum OscillatorSetting {
    /// `false`: no limit.
    Off(bool),
    /// The limit.
    On(OscillatorLimitDto),
}

/// A boolean or an object, as the schema says (serde's `untagged` would buffer the value
/// and read the limit from an array by position too).
impl<'de> Deserialize<'de> for OscillatorSetting {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Setting;
        impl<'de> serde::de::Visitor<'de> for Setting {
            type Value = OscillatorSetting;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("false, true or an object {omega_max, rise_rate}")
            }
            fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<Self::Value, E> {
                Ok(OscillatorSetting::Off(v))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                map: A,
            ) -> Result<Self::Value, A::Error> {
                OscillatorLimitDto::deserialize(serde::de::value::MapAccessDeserializer::new(map))
                    .map(OscillatorSetting::On)
            }
        }
        d.deserialize_any(Setting)
    }
}

fn invalid(detail: impl Into<String>, field: &str) -> ApiError {
    ApiError::new(ProblemType::InvalidField, detail, field)
}

fn mm2(v: [f64; 2]) -> [f64; 2] {
    [v[0] * LENGTH, v[1] * LENGTH]
}

fn m2(v: [f64; 2]) -> [f64; 2] {
    [v[0] / LENGTH, v[1] / LENGTH]
}

impl ReferenceDto {
    fn to_core(&self) -> Result<Reference, ApiError> {
        let members = [
            ("center", self.center.is_some()),
            ("ax", self.ax.is_some()),
            ("ay", self.ay.is_some()),
            ("omega", self.omega.is_some()),
            ("radius", self.radius.is_some()),
            ("phase", self.phase.is_some()),
            ("point", self.point.is_some()),
        ];
        let allowed: &[&str] = match self.kind {
            ReferenceKind::Figure8 => &["center", "ax", "ay", "omega"],
            ReferenceKind::Circle => &["center", "radius", "omega", "phase"],
            ReferenceKind::Hold => &["point"],
        };
        if let Some((name, _)) = members
            .iter()
            .find(|(name, set)| *set && !allowed.contains(name))
        {
            return Err(invalid(
                format!("`{name}` is not a member of a {:?} reference", self.kind),
                &format!("controller.reference.{name}"),
            ));
        }
        Ok(match self.kind {
            ReferenceKind::Figure8 => {
                let d = Figure8::default();
                Reference::Figure8(Figure8 {
                    center: self.center.map_or(d.center, mm2),
                    ax: self.ax.map_or(d.ax, |v| v * LENGTH),
                    ay: self.ay.map_or(d.ay, |v| v * LENGTH),
                    omega: self.omega.unwrap_or(d.omega),
                })
            }
            ReferenceKind::Circle => {
                let d = Circle::default();
                Reference::Circle(Circle {
                    center: self.center.map_or(d.center, mm2),
                    radius: self.radius.map_or(d.radius, |v| v * LENGTH),
                    omega: self.omega.unwrap_or(d.omega),
                    phase: self.phase.unwrap_or(d.phase),
                })
            }
            ReferenceKind::Hold => Reference::Hold(Hold {
                point: self
                    .point
                    .map_or(crate::control::reference::FOV_CENTER, mm2),
            }),
        })
    }

    fn from_core(r: &Reference) -> Self {
        match r {
            Reference::Figure8(f) => ReferenceDto {
                kind: ReferenceKind::Figure8,
                center: Some(m2(f.center)),
                ax: Some(f.ax / LENGTH),
                ay: Some(f.ay / LENGTH),
                omega: Some(f.omega),
                ..Default::default()
            },
            Reference::Circle(c) => ReferenceDto {
                kind: ReferenceKind::Circle,
                center: Some(m2(c.center)),
                radius: Some(c.radius / LENGTH),
                omega: Some(c.omega),
                phase: Some(c.phase),
                ..Default::default()
            },
            Reference::Hold(h) => ReferenceDto {
                kind: ReferenceKind::Hold,
                point: Some(m2(h.point)),
                ..Default::default()
            },
        }
    }
}

impl ControllerDto {
    /// The validated controller for `params` (built once to check everything); errors name
    /// `controller.<field>`.
    pub fn resolve(&self, params: &SwimmerParams) -> Result<ControllerSpec, ApiError> {
        let g = &self.gains;
        let oscillator_limit = match self.oscillator_limit {
            OscillatorSetting::Off(false) => None,
            OscillatorSetting::Off(true) => Some(OscillatorLimit::default()),
            OscillatorSetting::On(o) => {
                for (name, v) in [("omega_max", o.omega_max), ("rise_rate", o.rise_rate)] {
                    if !(v.is_finite() && v > 0.0) {
                        return Err(invalid(
                            "must be positive",
                            &format!("controller.oscillator_limit.{name}"),
                        ));
                    }
                }
                Some(OscillatorLimit {
                    omega_max: o.omega_max,
                    rise_rate: o.rise_rate,
                })
            }
        };
        if !(self.watchdog_secs.is_finite()
            && self.watchdog_secs > 0.0
            && self.watchdog_secs <= 3600.0)
        {
            return Err(invalid(
                format!(
                    "must be a positive number of seconds up to 3600 (got {})",
                    self.watchdog_secs
                ),
                "controller.watchdog_secs",
            ));
        }
        let spec = ControllerSpec {
            watchdog_secs: self.watchdog_secs,
            reference: self.reference.to_core()?,
            yaw: match self.yaw {
                YawDto::ZeroOrderHold => YawRealisation::ZeroOrderHold,
                YawDto::Continuous => YawRealisation::Continuous,
            },
            oscillator_limit,
            gains: TrackingGains {
                lambda_r: g.lambda_r,
                k1: g.k1,
                k2: g.k2,
                k3: g.k3,
                gamma0: g.gamma0,
                gamma1: g.gamma1,
                eps1: g.eps1,
            },
            switch: {
                let d = ControllerSpec::validated(Reference::default()).switch;
                SwitchConfig {
                    torque_deadband: self
                        .switch
                        .torque_deadband
                        .map_or(d.torque_deadband, |v| v * TORQUE),
                    torque_hysteresis: self
                        .switch
                        .torque_hysteresis
                        .map_or(d.torque_hysteresis, |v| v * TORQUE),
                    max_amplitude: self.switch.max_amplitude.or(d.max_amplitude),
                }
            },
        };
        spec.gains
            .validate()
            .map_err(|e| ApiError::from(e).under("controller.gains"))?;
        ControlLoop::new(params, &spec)?;
        Ok(spec)
    }

    /// The wire form of `spec`.
    pub fn new(spec: &ControllerSpec) -> Self {
        let g = spec.gains;
        ControllerDto {
            reference: ReferenceDto::from_core(&spec.reference),
            gains: GainsDto {
                lambda_r: g.lambda_r,
                k1: g.k1,
                k2: g.k2,
                k3: g.k3,
                gamma0: g.gamma0,
                gamma1: g.gamma1,
                eps1: g.eps1,
            },
            yaw: match spec.yaw {
                YawRealisation::ZeroOrderHold => YawDto::ZeroOrderHold,
                YawRealisation::Continuous => YawDto::Continuous,
            },
            oscillator_limit: match spec.oscillator_limit {
                None => OscillatorSetting::Off(false),
                Some(o) => OscillatorSetting::On(OscillatorLimitDto {
                    omega_max: o.omega_max,
                    rise_rate: o.rise_rate,
                }),
            },
            switch: SwitchDto {
                torque_deadband: Some(spec.switch.torque_deadband / TORQUE),
                torque_hysteresis: Some(spec.switch.torque_hysteresis / TORQUE),
                max_amplitude: spec.switch.max_amplitude,
            },
            watchdog_secs: spec.watchdog_secs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn controller_round_trip_and_field_names() {
        let params = SwimmerParams::default_preset();
        let spec = ControllerDto::default().resolve(&params).unwrap();
        assert_eq!(spec, ControllerSpec::validated(Reference::default()));
        let off: ControllerDto = serde_json::from_str(r#"{"oscillator_limit": false}"#).unwrap();
        assert_eq!(off.resolve(&params).unwrap().oscillator_limit, None);
        let dto = ControllerDto::new(&spec);
        assert_eq!(dto.reference.kind, ReferenceKind::Figure8);
        approx::assert_relative_eq!(dto.reference.ax.unwrap(), 2.5e-3);
        let field = |json: &str| {
            let d: ControllerDto = serde_json::from_str(json).unwrap();
            d.resolve(&params).unwrap_err().problem.errors[0]
                .field
                .clone()
        };
        assert_eq!(field(r#"{"gains": {"k3": 0}}"#), "controller.gains.k3");
        assert_eq!(
            field(r#"{"reference": {"kind": "circle", "radius": 0}}"#),
            "controller.reference.radius"
        );
        assert_eq!(
            field(r#"{"reference": {"kind": "hold", "radius": 1e-3}}"#),
            "controller.reference.radius"
        );
        assert_eq!(
            field(r#"{"switch": {"torque_deadband": -1}}"#),
            "controller.switch.torque_deadband"
        );
    }
}

//! Request forms of a session's configuration (SI units): the members a client may leave out,
//! resolved over the core's defaults and validated by the core's `validate`.
//!
//! Replies and stored specs use the core types themselves (`EstimatorConfig`, `RobustConfig`,
//! `Preset`, ...), which carry their own schema. A request has exactly the serde shape of the
//! core's `EstimatorConfig` (`{"kind": "sdc", "rho": [...], "filter": {"noise": {...}}}`), so a
//! config file written for the CLI can be posted as is; here every member is optional, `kind`
//! included, and a member of another kind is refused by name.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::api::problem::{ApiError, ProblemType};
use crate::estimate::{
    AdaptiveNoiseConfig, AdaptiveRhoConfig, CalibrationConfig, EkfConfig, EstimatorConfig,
    EstimatorKind, FilterConfig, GateConfig, HeadingBankConfig, InitialState, NoiseConfig,
    SdcConfig, SdcGain, SdcMode, SigmaPoints, UkfConfig,
    calibration::{GainConfig, RefinementConfig},
};
use crate::model::sdc::Rho;
use crate::model::{Preset, SwimmerParams};

/// Swimmer: a preset plus optional overrides (SI). `{}` is the default preset.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SwimmerRequest {
    /// Preset the parameters start from.
    pub preset: Preset,
    /// Mass, kg.
    #[schema(exclusive_minimum = 0.0)]
    pub mass: Option<f64>,
    /// Yaw inertia, kg·m².
    #[schema(exclusive_minimum = 0.0)]
    pub inertia: Option<f64>,
    /// Surge drag, N·s/m.
    #[schema(exclusive_minimum = 0.0)]
    pub xv1: Option<f64>,
    /// Sway drag, N·s/m.
    #[schema(exclusive_minimum = 0.0)]
    pub yv2: Option<f64>,
    /// Yaw drag, N·m·s.
    #[schema(exclusive_minimum = 0.0)]
    pub nv3: Option<f64>,
    /// Coulomb friction [surge N, sway N, yaw N·m], each ≥ 0.
    #[schema(value_type = Option<[crate::schema::NonNegative; 3]>, inline, min_items = 3, max_items = 3)]
    pub friction: Option<[f64; 3]>,
    /// Friction smoothing [m/s, rad/s], each > 0.
    #[schema(value_type = Option<[crate::schema::Positive; 2]>, inline, min_items = 2, max_items = 2)]
    pub friction_eps: Option<[f64; 2]>,
}

/// The swimmer parameters a session uses (SI).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SwimmerParamsDto {
    /// Preset the parameters started from.
    pub preset: Preset,
    /// Mass, kg.
    pub mass: f64,
    /// Yaw inertia, kg·m².
    pub inertia: f64,
    /// Surge drag, N·s/m.
    pub xv1: f64,
    /// Sway drag, N·s/m.
    pub yv2: f64,
    /// Yaw drag, N·m·s.
    pub nv3: f64,
    /// Coulomb friction [surge N, sway N, yaw N·m].
    #[schema(min_items = 3, max_items = 3)]
    pub friction: [f64; 3],
    /// Friction smoothing [m/s, rad/s].
    #[schema(min_items = 2, max_items = 2)]
    pub friction_eps: [f64; 2],
    /// Body width, m.
    pub width: f64,
    /// Body length, m.
    pub length: f64,
}

impl SwimmerParamsDto {
    /// The wire form of `p`.
    pub fn new(preset: Preset, p: &SwimmerParams) -> Self {
        SwimmerParamsDto {
            preset,
            mass: p.mass,
            inertia: p.inertia,
            xv1: p.xv1,
            yv2: p.yv2,
            nv3: p.nv3,
            friction: p.friction,
            friction_eps: p.friction_eps,
            width: p.width,
            length: p.length,
        }
    }
}

impl SwimmerRequest {
    /// The validated parameters; errors name `swimmer.<field>`.
    pub fn resolve(&self) -> Result<(Preset, SwimmerParams), ApiError> {
        let preset = self.preset;
        let mut p = SwimmerParams::preset(preset);
        let set = |dst: &mut f64, v: Option<f64>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut p.mass, self.mass);
        set(&mut p.inertia, self.inertia);
        set(&mut p.xv1, self.xv1);
        set(&mut p.yv2, self.yv2);
        set(&mut p.nv3, self.nv3);
        if let Some(f) = self.friction {
            p.friction = f;
        }
        if let Some(f) = self.friction_eps {
            p.friction_eps = f;
        }
        p.validate()
            .map_err(|e| ApiError::from(e).under_qualified("swimmer"))?;
        Ok((preset, p))
    }
}

/// Estimator settings of a new session: `kind` plus that kind's settings, every member
/// optional (core defaults). The members marked SDC (UKF) are refused for the other kinds.
/// The shape is the
/// serde shape of the core's `EstimatorConfig`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorRequest {
    /// Estimator kind.
    pub kind: EstimatorKind,
    /// SDC: convex weights ρ of A1–A5, non-negative, summing to 1 (default uniform 0.2).
    #[schema(value_type = Option<[crate::schema::Fraction; 5]>, inline, min_items = 5, max_items = 5)]
    pub rho: Option<[f64; 5]>,
    /// SDC: ε of the singularity-free blend, rad (default 0.1).
    #[schema(exclusive_minimum = 0.0)]
    pub eps_phi: Option<f64>,
    /// SDC: prescribed degree of stability α, 1/s, in [0, 50] (default 0).
    #[schema(minimum = 0.0, maximum = 50.0)]
    pub alpha: Option<f64>,
    /// SDC: Riccati factor c ∈ {1, 2} (default 1).
    #[schema(minimum = 1, maximum = 2)]
    pub riccati_factor: Option<u8>,
    /// SDC: covariance mode (default `propagate`).
    pub mode: Option<SdcMode>,
    /// SDC: gain matrix (default `hybrid`).
    pub gain: Option<SdcGain>,
    /// Shared filter settings.
    pub filter: FilterRequest,
    /// Online calibration of the actuator gains (default: thrust and torque gains estimated,
    /// and for the UKF the friction scale); absent members take the kind's defaults.
    pub calibration: Option<CalibrationRequest>,
    /// Heading hypotheses run while the heading is unknown (`initial.phi` absent or
    /// `initial.sigma_phi` ≥ 1 rad).
    pub heading_bank: Option<HeadingBankConfig>,
    /// UKF: sigma-point scaling (default α = 1, β = 2, κ = 0).
    pub sigma_points: Option<SigmaPoints>,
    /// SDC: adaptive ρ over the five factorisations (needs `gain: sdc`; default off).
    pub adaptive_rho: Option<AdaptiveRhoConfig>,
}

impl EstimatorRequest {
    /// Refuses the members that belong to another kind than `kind`.
    fn refuse_foreign(&self, kind: &str) -> Result<(), ApiError> {
        let members = [
            ("rho", "sdc", self.rho.is_some()),
            ("eps_phi", "sdc", self.eps_phi.is_some()),
            ("alpha", "sdc", self.alpha.is_some()),
            ("riccati_factor", "sdc", self.riccati_factor.is_some()),
            ("mode", "sdc", self.mode.is_some()),
            ("gain", "sdc", self.gain.is_some()),
            ("adaptive_rho", "sdc", self.adaptive_rho.is_some()),
            ("sigma_points", "ukf", self.sigma_points.is_some()),
        ];
        match members
            .iter()
            .find(|(_, owner, set)| *set && *owner != kind)
        {
            Some((name, owner, _)) => Err(ApiError::new(
                ProblemType::InvalidField,
                format!("`{name}` is a setting of the {owner} estimator, not of {kind}"),
                &format!("estimator.{name}"),
            )),
            None => Ok(()),
        }
    }

    fn calibration_over(&self, base: CalibrationConfig) -> CalibrationConfig {
        self.calibration.map_or(base, |c| c.over(base))
    }

    /// The validated core configuration; errors name `estimator.<field>`.
    pub fn resolve(&self) -> Result<EstimatorConfig, ApiError> {
        self.refuse_foreign(self.kind.as_str())?;
        let cfg = match self.kind {
            EstimatorKind::Ekf => EstimatorConfig::Ekf(EkfConfig {
                filter: self.filter.over(EkfConfig::default().filter),
                calibration: self.calibration_over(EkfConfig::default().calibration),
                heading_bank: self.heading_bank.unwrap_or_default(),
            }),
            EstimatorKind::Ukf => EstimatorConfig::Ukf(UkfConfig {
                sigma_points: self.sigma_points.unwrap_or_default(),
                filter: self.filter.over(UkfConfig::default().filter),
                calibration: self.calibration_over(UkfConfig::default().calibration),
                heading_bank: self.heading_bank.unwrap_or_default(),
            }),
            EstimatorKind::Sdc => {
                let d = SdcConfig::default();
                let rho = match self.rho {
                    Some(w) => Rho::new(w).map_err(|e| ApiError::from(e).under("estimator"))?,
                    None => d.rho,
                };
                EstimatorConfig::Sdc(SdcConfig {
                    rho,
                    eps_phi: self.eps_phi.unwrap_or(d.eps_phi),
                    alpha: self.alpha.unwrap_or(d.alpha),
                    riccati_factor: self.riccati_factor.unwrap_or(d.riccati_factor),
                    mode: self.mode.unwrap_or(d.mode),
                    gain: self.gain.unwrap_or(d.gain),
                    adaptive_rho: self.adaptive_rho.unwrap_or(d.adaptive_rho),
                    filter: self.filter.over(d.filter),
                    calibration: self.calibration_over(d.calibration),
                    heading_bank: self.heading_bank.unwrap_or_default(),
                })
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

/// Online calibration of a new session (`estimator.calibration`); absent members take the
/// kind's defaults. A gain given as an object is on unless it says `"enabled": false`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationRequest {
    /// Thrust gain k_F (plant thrust = k_F · F; default on).
    pub thrust: Option<GainConfig>,
    /// Torque gain k_τ (plant torque = k_τ · τ; default on).
    pub torque: Option<GainConfig>,
    /// Translational drag scale k_D (default off).
    pub drag: Option<GainConfig>,
    /// Coulomb friction scale k_f (default off; on with prior σ 0.3 for the UKF).
    pub friction: Option<GainConfig>,
    /// Actuation uncertainty left once a gain is estimated, fraction of |F| (default 0.02).
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub residual_noise: Option<f64>,
    /// Prior probability that the configured gains are exact (default 0.2).
    #[schema(minimum = 0.0, exclusive_maximum = 1.0)]
    pub nominal_prior: Option<f64>,
    /// Moving-horizon refinement (default on: window 600, every 90, iterations 2).
    pub refinement: Option<RefinementConfig>,
}

impl CalibrationRequest {
    fn over(&self, base: CalibrationConfig) -> CalibrationConfig {
        CalibrationConfig {
            thrust: self.thrust.unwrap_or(base.thrust),
            torque: self.torque.unwrap_or(base.torque),
            drag: self.drag.unwrap_or(base.drag),
            friction: self.friction.unwrap_or(base.friction),
            residual_noise: self.residual_noise.unwrap_or(base.residual_noise),
            nominal_prior: self.nominal_prior.unwrap_or(base.nominal_prior),
            refinement: self.refinement.unwrap_or(base.refinement),
        }
    }
}

/// Shared filter settings of a new session; absent members take the kind's defaults.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FilterRequest {
    /// Noise model.
    pub noise: NoiseConfig,
    /// χ² innovation gate.
    pub gate: GateConfig,
    /// Largest accepted gap between frames, s (default 10).
    #[schema(exclusive_minimum = 0.0)]
    pub max_gap: Option<f64>,
    /// Largest substep of the nonlinear prediction, s (default 1/30 for ekf and ukf, 1/60 for
    /// sdc).
    #[schema(exclusive_minimum = 0.0)]
    pub max_substep: Option<f64>,
    /// Innovation-adaptive process noise.
    pub adaptive: AdaptiveNoiseConfig,
}

impl FilterRequest {
    fn over(&self, base: FilterConfig) -> FilterConfig {
        FilterConfig {
            noise: self.noise,
            gate: self.gate,
            max_gap: self.max_gap.unwrap_or(base.max_gap),
            max_substep: self.max_substep.unwrap_or(base.max_substep),
            adaptive: self.adaptive,
        }
    }
}

/// Initial state and its uncertainty (SI; heading prior `phi` ± `sigma_phi`): the wire form
/// of the core's `InitialState`, which always has a heading. Here `phi` may be absent, which
/// means unknown (`InitialState::sigma_phi_for`); replies carry it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct InitialDto {
    /// x, m (default 3.645e-3).
    pub x: f64,
    /// y, m (default 3.645e-3).
    pub y: f64,
    /// Heading prior, rad. Absent: the heading is unknown (σ_φ = π), and a bank of heading
    /// hypotheses acquires it (`estimator.heading_bank`).
    #[serde(default)]
    pub phi: Option<f64>,
    /// ẋ, m/s (default 0).
    pub vx: f64,
    /// ẏ, m/s (default 0).
    pub vy: f64,
    /// φ̇, rad/s (default 0).
    pub omega: f64,
    /// σ of the position prior, m (default 1e-4).
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_pos: f64,
    /// σ of the velocity prior, m/s (default 1e-3).
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_vel: f64,
    /// σ of the heading prior, rad (default 0.5 with `phi`, π without: unknown). From 1 rad
    /// on, a bank of heading hypotheses acquires the heading.
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_phi: Option<f64>,
    /// σ of the yaw-rate prior, rad/s (default 0.5).
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_omega: f64,
}

impl Default for InitialDto {
    /// The core's defaults, with the heading unknown (no `phi`).
    fn default() -> Self {
        InitialDto {
            phi: None,
            sigma_phi: None,
            ..InitialState::default().into()
        }
    }
}

// === conversions ===

impl From<InitialState> for InitialDto {
    fn from(i: InitialState) -> Self {
        InitialDto {
            x: i.x,
            y: i.y,
            phi: Some(i.phi),
            vx: i.vx,
            vy: i.vy,
            omega: i.omega,
            sigma_pos: i.sigma_pos,
            sigma_vel: i.sigma_vel,
            sigma_phi: Some(i.sigma_phi),
            sigma_omega: i.sigma_omega,
        }
    }
}

impl InitialDto {
    /// The validated initial state; errors name `initial.<field>`.
    pub fn resolve(&self) -> Result<InitialState, ApiError> {
        let i = InitialState {
            x: self.x,
            y: self.y,
            phi: self.phi.unwrap_or(0.0),
            vx: self.vx,
            vy: self.vy,
            omega: self.omega,
            sigma_pos: self.sigma_pos,
            sigma_vel: self.sigma_vel,
            sigma_phi: InitialState::sigma_phi_for(self.phi, self.sigma_phi),
            sigma_omega: self.sigma_omega,
        };
        i.validate()?;
        Ok(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimator_wire_shape_is_the_core_shape() {
        let mut sdc = SdcConfig::default();
        sdc.filter.noise.sigma_pos = 6e-5;
        sdc.mode = SdcMode::Care;
        for cfg in [EstimatorConfig::Sdc(sdc), EstimatorConfig::default()] {
            let core = serde_json::to_value(&cfg).unwrap();
            let req: EstimatorRequest = serde_json::from_value(core.clone()).unwrap();
            assert_eq!(req.resolve().unwrap(), cfg);
        }
        let d: EstimatorRequest = serde_json::from_str(r#"{"kind": "sdc"}"#).unwrap();
        assert_eq!(
            d.resolve().unwrap(),
            EstimatorConfig::Sdc(SdcConfig::default())
        );
        let d: EstimatorRequest = serde_json::from_str(r#"{}"#).unwrap();
        assert_eq!(d.resolve().unwrap(), EstimatorConfig::default());
        // A partial filter keeps the kind's other defaults.
        let d: EstimatorRequest =
            serde_json::from_str(r#"{"filter": {"noise": {"sigma_pos": 6e-5}}}"#).unwrap();
        let EstimatorConfig::Ekf(e) = d.resolve().unwrap() else {
            panic!()
        };
        assert_eq!(
            e.filter.max_substep,
            EkfConfig::default().filter.max_substep
        );
        assert_eq!(e.filter.noise.sigma_pos, 6e-5);
        let d: EstimatorRequest = serde_json::from_str(r#"{"rho": [1, 0, 0, 0, 0]}"#).unwrap();
        assert_eq!(
            d.resolve().unwrap_err().problem.errors[0].field,
            "estimator.rho"
        );
    }

    #[test]
    fn validation_names_fields() {
        // The field the first error of an estimator request names.
        let field = |json: &str| {
            let req: EstimatorRequest = serde_json::from_str(json).unwrap();
            req.resolve().unwrap_err().problem.errors[0].field.clone()
        };
        for (json, expected) in [
            (
                r#"{"kind": "sdc", "rho": [0.5, 0.5, 0.5, 0, 0]}"#,
                "estimator.rho",
            ),
            (
                r#"{"kind": "sdc", "rho": [1.2, -0.2, 0, 0, 0]}"#,
                "estimator.rho[1]",
            ),
            (
                r#"{"kind": "ekf", "filter": {"noise": {"sigma_pos": -1}}}"#,
                "estimator.filter.noise.sigma_pos",
            ),
            (r#"{"kind": "sdc", "alpha": 99}"#, "estimator.alpha"),
            (
                r#"{"kind": "sdc", "riccati_factor": 3}"#,
                "estimator.riccati_factor",
            ),
            // A rule over several noise fields names their common parent.
            (
                r#"{"filter": {"noise": {"accel_psd": 0, "thrust_noise": 0}}}"#,
                "estimator.filter.noise",
            ),
        ] {
            assert_eq!(field(json), expected, "{json}");
        }
        let init = InitialDto {
            sigma_phi: Some(0.0),
            ..Default::default()
        };
        assert_eq!(
            init.resolve().unwrap_err().problem.errors[0].field,
            "initial.sigma_phi"
        );
        let sw = SwimmerRequest {
            mass: Some(-1.0),
            ..Default::default()
        };
        assert_eq!(
            sw.resolve().unwrap_err().problem.errors[0].field,
            "swimmer.mass"
        );
        let sw = SwimmerRequest {
            friction: Some([0.0, -1.0, 0.0]),
            ..Default::default()
        };
        assert_eq!(
            sw.resolve().unwrap_err().problem.errors[0].field,
            "swimmer.friction[1]"
        );
    }
}

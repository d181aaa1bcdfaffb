//! Estimator configuration (SI units, serde with documented defaults).

use serde::{Deserialize, Serialize};

use super::EstimateError;
use super::bank::HeadingBankConfig;
use super::calibration::CalibrationConfig;
use crate::model::sdc::Rho;

/// Measurement and process noise (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = NoiseDto)]
pub struct NoiseConfig {
    /// Ultrasound position noise σ per axis, m (default 5e-5).
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_pos: f64,
    /// Fuse finite-difference velocities as measurements (default false: positions only,
    /// model.md §3.5 — their noise √2σ/Δt ≈ 2 mm/s dwarfs a 0.5 mm/s swimmer).
    pub use_velocity: bool,
    /// Velocity noise σ, m/s; null (`None`) → √2 σ_pos / Δt.
    #[schema(exclusive_minimum = 0.0)]
    pub sigma_vel: Option<f64>,
    /// Thrust uncertainty as a fraction of |F| (white acceleration noise, default 0.05).
    #[schema(minimum = 0.0)]
    pub thrust_noise: f64,
    /// Torque uncertainty as a fraction of |τ| (default 0.05).
    #[schema(minimum = 0.0)]
    pub torque_noise: f64,
    /// Correlation time of the actuation fluctuations, s (default 0.02).
    #[schema(exclusive_minimum = 0.0)]
    pub correlation_time: f64,
    /// Floor of the acceleration noise spectral density, m²/s³ (default 1e-9).
    #[schema(minimum = 0.0)]
    pub accel_psd: f64,
    /// Floor of the yaw acceleration noise spectral density, rad²/s³ (default 1e-4).
    #[schema(minimum = 0.0)]
    pub yaw_accel_psd: f64,
    /// Position random-walk density keeping P well conditioned, m²/s (default 1e-12).
    #[schema(minimum = 0.0)]
    pub position_psd: f64,
    /// Heading random-walk density, rad²/s (default 1e-6).
    #[schema(minimum = 0.0)]
    pub heading_psd: f64,
}

impl Default for NoiseConfig {
    fn default() -> Self {
        NoiseConfig {
            sigma_pos: 5e-5,
            use_velocity: false,
            sigma_vel: None,
            thrust_noise: 0.05,
            torque_noise: 0.05,
            correlation_time: 0.02,
            accel_psd: 1e-9,
            yaw_accel_psd: 1e-4,
            position_psd: 1e-12,
            heading_psd: 1e-6,
        }
    }
}

/// χ² innovation gate per scalar channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = GateDto)]
pub struct GateConfig {
    /// Gate on (default true).
    pub enabled: bool,
    /// Threshold on ν²/s (1 degree of freedom; default 16, i.e. 4σ).
    #[schema(exclusive_minimum = 0.0)]
    pub threshold: f64,
    /// After this many consecutive rejections on a channel the next frame is accepted with
    /// an inflated covariance (re-acquisition instead of lock-out; default 10).
    #[schema(format = Int64, maximum = 4294967295_u64)]
    pub reacquire_after: u32,
}

impl Default for GateConfig {
    fn default() -> Self {
        GateConfig {
            enabled: true,
            threshold: 16.0,
            reacquire_after: 10,
        }
    }
}

/// Innovation-adaptive process noise (covariance matching, Mehra 1970; Mohamed & Schwarz
/// 1999): when the mean normalised innovation stays above `threshold`, the model is wrong
/// somewhere the states do not cover (friction, drag, a disturbance), and the process noise is
/// scaled by `(mean / threshold)²`, at most `max_scale`, so the filter widens and keeps
/// believing the measurements instead of gating them away. The mean is an exponentially
/// weighted average over `window` seconds of every present channel's ν²/s (gated ones included,
/// each capped at 25).
///
/// The mean square misses a model error that the filter absorbs with small, steady corrections
/// (a torque gain learned wrong while the heading was being acquired: the heading then drifts at
/// the yaw-rate error and each frame's innovation is a fraction of σ, all of one sign). The
/// **innovation-bias fading** catches it: the same window's mean of each position channel's
/// ν/√s is a z-score, `mean / √(β/(2−β))` (β the weight per frame), which a consistent filter
/// keeps N(0, 1). Above `bias_threshold` the posterior covariance is faded by
/// λ = 1 + `fading` · min(z²/threshold² − 1, 10) per 1/30 s before the next prediction (a
/// fading-memory filter, Fagin 1964; the strong tracking filter's use of it, Zhou & Frank 1996),
/// so that evidence gathered under the wrong model weighs less. No gain's variance grows past
/// its prior and the heading's past (0.5 rad)²: fading never undoes a heading acquisition. The
/// threshold 3 fades no frame of the golden runs with calibration on; 2.5 would win a few more
/// Monte Carlo runs but moved the SDC's figure-8 closed loop on one seed of 20 from 0.20 to 0.39
/// widths (docs/science.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveNoiseConfig {
    /// Adapt (default true).
    pub enabled: bool,
    /// Averaging time of the innovation statistic, s, in (0, 60] (default 2).
    #[schema(exclusive_minimum = 0.0, maximum = 60.0)]
    pub window: f64,
    /// Mean ν²/s per channel above which the noise grows, in [1, 25] (default 2; a consistent
    /// filter's is 1, and over 2 s its average exceeds 2 by chance about once an hour).
    #[schema(minimum = 1.0, maximum = 25.0)]
    pub threshold: f64,
    /// Largest scale of the process noise, in [1, 10000] (default 100).
    #[schema(minimum = 1.0, maximum = 10000.0)]
    pub max_scale: f64,
    /// z-score of a position channel's mean normalised innovation over `window` above which
    /// the covariance fades, in [1, 10] (default 3).
    #[schema(minimum = 1.0, maximum = 10.0)]
    pub bias_threshold: f64,
    /// Fading gain, in [0, 10] (default 0.3; 0 turns the fading off).
    #[schema(minimum = 0.0, maximum = 10.0)]
    pub fading: f64,
}

impl Default for AdaptiveNoiseConfig {
    fn default() -> Self {
        AdaptiveNoiseConfig {
            enabled: true,
            window: 2.0,
            threshold: 2.0,
            max_scale: 100.0,
            bias_threshold: 3.0,
            fading: 0.3,
        }
    }
}

impl AdaptiveNoiseConfig {
    /// Validates every field; errors name `adaptive.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        let ranges = [
            ("adaptive.window", self.window, 0.0, 60.0, false),
            ("adaptive.threshold", self.threshold, 1.0, 25.0, true),
            ("adaptive.max_scale", self.max_scale, 1.0, 1e4, true),
            (
                "adaptive.bias_threshold",
                self.bias_threshold,
                1.0,
                10.0,
                true,
            ),
            ("adaptive.fading", self.fading, 0.0, 10.0, true),
        ];
        for (name, v, lo, hi, closed) in ranges {
            let above = if closed { v >= lo } else { v > lo };
            if !(v.is_finite() && above && v <= hi) {
                return Err(EstimateError::field(
                    name,
                    format!(
                        "must be in {}{lo}, {hi}] (got {})",
                        if closed { "[" } else { "(" },
                        super::calibration::short(v)
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Settings shared by both estimators.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = FilterDto)]
pub struct FilterConfig {
    /// Noise model.
    pub noise: NoiseConfig,
    /// Innovation gate.
    pub gate: GateConfig,
    /// Largest accepted gap between frames, s (default 10).
    #[schema(exclusive_minimum = 0.0)]
    pub max_gap: f64,
    /// Largest substep of the nonlinear prediction, s (default 1/30 for ekf and ukf; 1/60 for
    /// sdc: two exponential Rosenbrock steps per 30 FPS frame, as the SDC estimator's heading
    /// is sensitive to it, 2.0° → 0.34° RMSE on circle_default going from one to two).
    #[schema(exclusive_minimum = 0.0)]
    pub max_substep: f64,
    /// Innovation-adaptive process noise.
    pub adaptive: AdaptiveNoiseConfig,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            noise: NoiseConfig::default(),
            gate: GateConfig::default(),
            max_gap: 10.0,
            max_substep: 1.0 / 60.0,
            adaptive: AdaptiveNoiseConfig::default(),
        }
    }
}

impl FilterConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        self.adaptive.validate()?;
        let n = &self.noise;
        let positive = [
            ("noise.sigma_pos", n.sigma_pos),
            ("noise.correlation_time", n.correlation_time),
            ("max_gap", self.max_gap),
            ("max_substep", self.max_substep),
            ("gate.threshold", self.gate.threshold),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(EstimateError::field(
                    name,
                    format!("must be positive and finite (got {v})"),
                ));
            }
        }
        let non_negative = [
            ("noise.thrust_noise", n.thrust_noise),
            ("noise.torque_noise", n.torque_noise),
            ("noise.accel_psd", n.accel_psd),
            ("noise.yaw_accel_psd", n.yaw_accel_psd),
            ("noise.position_psd", n.position_psd),
            ("noise.heading_psd", n.heading_psd),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(EstimateError::field(
                    name,
                    format!("must be non-negative and finite (got {v})"),
                ));
            }
        }
        if let Some(v) = n.sigma_vel
            && !(v.is_finite() && v > 0.0)
        {
            return Err(EstimateError::field(
                "noise.sigma_vel",
                format!("must be positive (got {v})"),
            ));
        }
        if n.accel_psd + n.thrust_noise == 0.0 || n.yaw_accel_psd + n.torque_noise == 0.0 {
            return Err(EstimateError::field(
                "noise",
                "must not vanish: accel_psd + thrust_noise and yaw_accel_psd + torque_noise must be positive",
            ));
        }
        Ok(())
    }
}

/// EKF configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = EkfDto)]
pub struct EkfConfig {
    /// Shared filter settings (default `max_substep` 1/30 s: one Rosenbrock step per frame,
    /// which is as accurate as four on the golden runs; also when `filter` is given in part).
    #[serde(deserialize_with = "ekf_filter")]
    pub filter: FilterConfig,
    /// Online calibration (default: thrust and torque gains estimated).
    pub calibration: CalibrationConfig,
    /// Heading hypotheses while the heading is unknown.
    pub heading_bank: HeadingBankConfig,
}

impl EkfConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        self.filter.validate()?;
        self.calibration.validate()?;
        self.heading_bank.validate()
    }
}

/// A (possibly partial) `filter` object of an EKF: missing members take the EKF's defaults,
/// not [`FilterConfig::default`]'s (which differ in `max_substep`).
pub(crate) fn ekf_filter<'de, D: serde::Deserializer<'de>>(d: D) -> Result<FilterConfig, D::Error> {
    #[derive(Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Partial {
        noise: NoiseConfig,
        gate: GateConfig,
        max_gap: f64,
        max_substep: f64,
        adaptive: AdaptiveNoiseConfig,
    }
    impl Default for Partial {
        fn default() -> Self {
            let f = EkfConfig::default().filter;
            Partial {
                noise: f.noise,
                gate: f.gate,
                max_gap: f.max_gap,
                max_substep: f.max_substep,
                adaptive: f.adaptive,
            }
        }
    }
    let p = Partial::deserialize(d)?;
    Ok(FilterConfig {
        noise: p.noise,
        gate: p.gate,
        max_gap: p.max_gap,
        max_substep: p.max_substep,
        adaptive: p.adaptive,
    })
}

impl Default for EkfConfig {
    fn default() -> Self {
        EkfConfig {
            filter: FilterConfig {
                max_substep: 1.0 / 30.0,
                ..FilterConfig::default()
            },
            calibration: CalibrationConfig::default(),
            heading_bank: HeadingBankConfig::default(),
        }
    }
}

/// How the SDC estimator obtains P each frame (model.md §3.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
#[schema(as = SdcModeDto)]
pub enum SdcMode {
    /// Propagate P with Φ = e^{A(ρ,q)Δt} (SDC-KF; recommended, the default).
    #[default]
    Propagate,
    /// Solve the filter-form CARE with A(ρ, q) every frame (the thesis's SDRE observer).
    Care,
}

/// Which matrix provides the SDC estimator's gain (model.md §2.4).
///
/// The default is `Hybrid`: the thesis's heading coupling (`Sdc`) routes ρ-weighted damping
/// terms through C·q_j/q5 into the heading column, which is not the dynamics' sensitivity to
/// heading (that is the thrust direction, −F sin φ/m), depends on where the lab frame puts
/// φ = 0 and fades as 1/|q5|; it cannot pull a wrong heading back
/// (`sdc_thesis_gain_loses_a_wrong_heading_the_hybrid_recovers_it` in the estimator tests, and
/// model.md §3.6). `Sdc` stays available, faithful to the thesis, for reproduction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
#[schema(as = SdcGainDto)]
pub enum SdcGain {
    /// Σρ_i A_i(q) with the ε-blend (the thesis's estimator).
    Sdc,
    /// A1 velocity block (sway friction factored in) plus the Jacobian heading column
    /// (rotation invariant; the default).
    #[default]
    Hybrid,
}

/// Adaptive ρ (the thesis's future work), done as a multiple-model estimator (Blom &
/// Bar-Shalom's IMM): the weights of the five factorisations are model probabilities, mixed
/// each frame through a transition that keeps each model with probability `stay` (else jumps
/// to any, uniformly), then multiplied by the likelihood of the frame's positions under each
/// factorisation's own prior covariance, with a `floor`. The frame's gain uses the mixed
/// weights from before the frame (causal). Only meaningful with `gain: sdc` (the hybrid gain
/// ignores ρ).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveRhoConfig {
    /// Adapt ρ (default false: ρ as configured).
    pub enabled: bool,
    /// Probability of keeping the same factorisation from one frame to the next, in [0.5, 1]
    /// (default 0.98).
    #[schema(minimum = 0.5, maximum = 1.0)]
    pub stay: f64,
    /// Smallest weight of any factorisation, in [0, 0.2) (default 0.01).
    #[schema(minimum = 0.0, exclusive_maximum = 0.2)]
    pub floor: f64,
}

impl Default for AdaptiveRhoConfig {
    fn default() -> Self {
        AdaptiveRhoConfig {
            enabled: false,
            stay: 0.98,
            floor: 0.01,
        }
    }
}

/// SDC estimator configuration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
#[schema(as = SdcDto)]
pub struct SdcConfig {
    /// Convex weights ρ of A1–A5: non-negative, summing to 1 (default uniform 0.2).
    #[schema(value_type = [crate::schema::Fraction; 5], inline, min_items = 5, max_items = 5)]
    pub rho: Rho,
    /// ε of the singularity-free blend, rad (default 0.1).
    #[schema(exclusive_minimum = 0.0)]
    pub eps_phi: f64,
    /// Prescribed degree of stability α, 1/s, in [0, 50] (default 0).
    #[schema(minimum = 0.0, maximum = 50.0)]
    pub alpha: f64,
    /// Riccati factor c ∈ {1, 2} of the CARE's quadratic term (default 1).
    #[schema(minimum = 1, maximum = 2)]
    pub riccati_factor: u8,
    /// Propagated or per-frame CARE covariance.
    pub mode: SdcMode,
    /// Gain matrix.
    pub gain: SdcGain,
    /// Shared filter settings.
    pub filter: FilterConfig,
    /// Online calibration (default: thrust and torque gains estimated; in `mode: care` the
    /// CARE gives the kinematic block and the gains' block is propagated).
    pub calibration: CalibrationConfig,
    /// Heading hypotheses while the heading is unknown.
    pub heading_bank: HeadingBankConfig,
    /// Adaptive ρ (with `gain: sdc`).
    pub adaptive_rho: AdaptiveRhoConfig,
}

impl Default for SdcConfig {
    fn default() -> Self {
        SdcConfig {
            rho: Rho::UNIFORM,
            eps_phi: 0.1,
            alpha: 0.0,
            riccati_factor: 1,
            mode: SdcMode::Propagate,
            gain: SdcGain::Hybrid,
            filter: FilterConfig::default(),
            calibration: CalibrationConfig::default(),
            heading_bank: HeadingBankConfig::default(),
            adaptive_rho: AdaptiveRhoConfig::default(),
        }
    }
}

impl SdcConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        self.filter.validate()?;
        if !(self.eps_phi.is_finite() && self.eps_phi > 0.0) {
            return Err(EstimateError::field(
                "eps_phi",
                format!("must be positive (got {})", self.eps_phi),
            ));
        }
        if !(self.alpha.is_finite() && (0.0..=50.0).contains(&self.alpha)) {
            return Err(EstimateError::field(
                "alpha",
                format!("must be in [0, 50] 1/s (got {})", self.alpha),
            ));
        }
        if !matches!(self.riccati_factor, 1 | 2) {
            return Err(EstimateError::field(
                "riccati_factor",
                format!("must be 1 or 2 (got {})", self.riccati_factor),
            ));
        }
        self.calibration.validate()?;
        self.heading_bank.validate()?;
        let a = &self.adaptive_rho;
        if !(a.stay.is_finite() && (0.5..=1.0).contains(&a.stay)) {
            return Err(EstimateError::field(
                "adaptive_rho.stay",
                format!(
                    "must be in [0.5, 1] (got {})",
                    super::calibration::short(a.stay)
                ),
            ));
        }
        if !(a.floor.is_finite() && (0.0..0.2).contains(&a.floor)) {
            return Err(EstimateError::field(
                "adaptive_rho.floor",
                format!(
                    "must be in [0, 0.2) (got {})",
                    super::calibration::short(a.floor)
                ),
            ));
        }
        if a.enabled && (self.gain != SdcGain::Sdc || self.mode != SdcMode::Propagate) {
            return Err(EstimateError::field(
                "adaptive_rho.enabled",
                "needs gain sdc and mode propagate (the hybrid gain ignores ρ; the CARE mode has no per-factorisation prior)",
            ));
        }
        Ok(())
    }
}

/// Initial state and its uncertainty (SI). Velocities default to zero.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitialState {
    /// x, m.
    pub x: f64,
    /// y, m.
    pub y: f64,
    /// Heading prior, rad.
    pub phi: f64,
    /// ẋ, m/s.
    pub vx: f64,
    /// ẏ, m/s.
    pub vy: f64,
    /// φ̇, rad/s.
    pub omega: f64,
    /// σ of the position prior, m (default 1e-4).
    pub sigma_pos: f64,
    /// σ of the velocity prior, m/s (default 1e-3).
    pub sigma_vel: f64,
    /// σ of the heading prior, rad (default 0.5).
    pub sigma_phi: f64,
    /// σ of the yaw-rate prior, rad/s (default 0.5).
    pub sigma_omega: f64,
}

impl Default for InitialState {
    fn default() -> Self {
        InitialState {
            x: 3.645e-3,
            y: 3.645e-3,
            phi: 0.0,
            vx: 0.0,
            vy: 0.0,
            omega: 0.0,
            sigma_pos: 1e-4,
            sigma_vel: 1e-3,
            sigma_phi: 0.5,
            sigma_omega: 0.5,
        }
    }
}

impl InitialState {
    /// σ_φ of a heading nobody knows, rad: the whole circle. From
    /// [`super::bank::BANK_SIGMA_PHI`] on, a heading bank acquires the heading.
    pub const UNKNOWN_SIGMA_PHI: f64 = std::f64::consts::PI;

    /// σ_φ of a prior given as an optional heading and an optional σ_φ: σ_φ if given, else
    /// the default 0.5 rad with a heading, else [`Self::UNKNOWN_SIGMA_PHI`] (no heading: φ = 0
    /// stands for "unknown").
    pub fn sigma_phi_for(phi: Option<f64>, sigma_phi: Option<f64>) -> f64 {
        match (sigma_phi, phi) {
            (Some(s), _) => s,
            (None, Some(_)) => InitialState::default().sigma_phi,
            (None, None) => Self::UNKNOWN_SIGMA_PHI,
        }
    }

    /// Validates every field.
    pub fn validate(&self) -> Result<(), EstimateError> {
        for (name, v) in [
            ("initial.x", self.x),
            ("initial.y", self.y),
            ("initial.phi", self.phi),
            ("initial.vx", self.vx),
            ("initial.vy", self.vy),
            ("initial.omega", self.omega),
        ] {
            if !v.is_finite() {
                return Err(EstimateError::field(name, "must be finite"));
            }
        }
        for (name, v) in [
            ("initial.sigma_pos", self.sigma_pos),
            ("initial.sigma_vel", self.sigma_vel),
            ("initial.sigma_phi", self.sigma_phi),
            ("initial.sigma_omega", self.sigma_omega),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(EstimateError::field(
                    name,
                    format!("must be positive (got {v})"),
                ));
            }
        }
        Ok(())
    }
}

/// Deserialises a UKF's `calibration`: fields not given take the UKF's defaults (the friction
/// scale on), not [`CalibrationConfig::default`]'s.
pub(crate) fn ukf_calibration<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<CalibrationConfig, D::Error> {
    use super::calibration::{GainConfig, RefinementConfig};
    #[derive(Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Partial {
        thrust: GainConfig,
        torque: GainConfig,
        drag: GainConfig,
        friction: GainConfig,
        residual_noise: f64,
        nominal_prior: f64,
        refinement: RefinementConfig,
    }
    impl Default for Partial {
        fn default() -> Self {
            let c = super::UkfConfig::default().calibration;
            Partial {
                thrust: c.thrust,
                torque: c.torque,
                drag: c.drag,
                friction: c.friction,
                residual_noise: c.residual_noise,
                nominal_prior: c.nominal_prior,
                refinement: c.refinement,
            }
        }
    }
    let p = Partial::deserialize(d)?;
    Ok(CalibrationConfig {
        thrust: p.thrust,
        torque: p.torque,
        drag: p.drag,
        friction: p.friction,
        residual_noise: p.residual_noise,
        nominal_prior: p.nominal_prior,
        refinement: p.refinement,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A partial `filter` keeps the estimator's own defaults for what it leaves out.
    #[test]
    fn a_partial_filter_keeps_the_estimators_defaults() {
        let ekf: EkfConfig =
            serde_json::from_str(r#"{"filter": {"noise": {"sigma_pos": 3e-5}}}"#).unwrap();
        assert_eq!(ekf.filter.max_substep, 1.0 / 30.0);
        assert_eq!(ekf.filter.noise.sigma_pos, 3e-5);
        assert_eq!(
            ekf.filter.noise.correlation_time,
            NoiseConfig::default().correlation_time
        );
        let empty: EkfConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(empty, EkfConfig::default());
        let explicit: EkfConfig =
            serde_json::from_str(r#"{"filter": {"max_substep": 0.01}}"#).unwrap();
        assert_eq!(explicit.filter.max_substep, 0.01);
        assert!(serde_json::from_str::<EkfConfig>(r#"{"filter": {"bogus": 1}}"#).is_err());
        let sdc: SdcConfig = serde_json::from_str(r#"{"filter": {"max_gap": 5}}"#).unwrap();
        assert_eq!(sdc.filter.max_substep, 1.0 / 60.0);
        // Round trip.
        let back: EkfConfig = serde_json::from_str(&serde_json::to_string(&ekf).unwrap()).unwrap();
        assert_eq!(back, ekf);
    }
}

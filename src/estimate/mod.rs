//! State estimators: the SDC estimator (thesis §4.3, the contribution) and the EKF baseline.
//!
//! Both run the continuous–discrete pipeline of model.md §3.5 and share [`filter::Filter`]:
//! nonlinear prediction with f(q, u) (stiff-safe, [`crate::model::integrate`]), covariance
//! propagation with a linearisation A — the SDC combination Σρ_i A_i(q) for the SDC estimator,
//! the analytic Jacobian for the EKF — and sequential scalar updates per transducer with a χ²
//! gate and the Joseph form. The public API is SI; internally everything is mm·mg·s.

pub mod bank;
pub mod calibration;
pub mod config;
pub mod ekf;
pub mod filter;
pub mod limits;
pub mod process;
pub mod refine;
pub mod robust;
pub mod sdc;
pub mod ukf;

pub use bank::{HeadingBank, HeadingBankConfig};
pub use calibration::{CalibrationConfig, CalibrationEstimate, Gain, GainConfig, GainEstimate};
pub use config::{
    AdaptiveNoiseConfig, AdaptiveRhoConfig, EkfConfig, FilterConfig, GateConfig, InitialState,
    NoiseConfig, SdcConfig, SdcGain, SdcMode,
};
pub use ekf::Ekf;
pub use sdc::SdcEstimator;
pub use ukf::{SigmaPoints, Ukf, UkfConfig};

use serde::{Deserialize, Serialize};

use crate::model::{State, StateCov, SwimmerParams};

/// Generalised force applied over the interval that ends at a step's timestamp (SI: N, N·m).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct AppliedInput {
    /// Thrust, N.
    pub force: f64,
    /// Torque, N·m.
    pub torque: f64,
}

/// One ultrasound frame; each transducer may report separately (SI: m, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Measurement {
    /// x from transducer 1, m.
    pub x: Option<f64>,
    /// y from transducer 2, m.
    pub y: Option<f64>,
    /// Finite-difference ẋ, m/s (used only when the noise config enables velocities).
    pub vx: Option<f64>,
    /// Finite-difference ẏ, m/s.
    pub vy: Option<f64>,
}

impl Measurement {
    /// A frame with both positions.
    pub fn position(x: f64, y: f64) -> Self {
        Measurement {
            x: Some(x),
            y: Some(y),
            vx: None,
            vy: None,
        }
    }
}

/// The scalar measurement channels, in update order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Channel {
    /// x position.
    X,
    /// y position.
    Y,
    /// ẋ.
    Vx,
    /// ẏ.
    Vy,
}

impl Channel {
    /// All channels.
    pub const ALL: [Channel; 4] = [Channel::X, Channel::Y, Channel::Vx, Channel::Vy];
    /// State index measured by this channel.
    pub const fn state_index(self) -> usize {
        match self {
            Channel::X => 0,
            Channel::Y => 2,
            Channel::Vx => 1,
            Channel::Vy => 3,
        }
    }
}

/// What happened to each channel in one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChannelOutcome {
    /// Not present in the frame (or velocities disabled).
    #[default]
    Absent,
    /// Fused.
    Accepted,
    /// Rejected by the χ² innovation gate.
    Gated,
    /// Accepted after too many consecutive rejections, with the covariance inflated.
    Reacquired,
}

/// Where the gain of a step came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GainMethod {
    /// No prediction: the first frame, or a second transducer's reading at the same
    /// timestamp as the previous frame (asynchronous axes, fused in time order).
    UpdateOnly,
    /// P propagated through Φ = e^{AΔt} with the EKF Jacobian.
    EkfJacobian,
    /// P propagated with the SDC combination A(ρ, q) (the SDC-KF form, model.md §3.4.2).
    SdcPropagated,
    /// P from the filter-form CARE with A(ρ, q) solved this frame (thesis 4.3.11).
    SdcCare,
    /// The CARE had no verified stabilising solution this frame; P was propagated instead.
    SdcCareFallback,
    /// P from the unscented transform of the posterior's sigma points (UKF).
    Unscented,
}

/// Statistics of a CARE solve (SDRE mode only).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CareStats {
    /// Newton / sign iterations used.
    pub iterations: u32,
    /// Relative residual of the accepted solution.
    pub residual: f64,
    /// Whether the warm (Newton–Kleinman) path was enough.
    pub warm: bool,
}

/// The output of one step (SI units). `Copy`, so producing it allocates nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Time of the estimate, s.
    pub t: f64,
    /// [x, ẋ, y, ẏ, φ, φ̇] in m, m/s, rad (unwrapped), rad/s.
    pub state: State,
    /// State covariance in SI units.
    pub covariance: StateCov,
    /// Online calibration: the current gains and their σ (`None` when nothing is calibrated).
    pub calibration: Option<CalibrationEstimate>,
    /// Normalised innovation squared, summed over the fused channels.
    pub nis: f64,
    /// Number of fused channels (degrees of freedom of `nis`).
    pub nis_dof: u8,
    /// ln p(z | prior) of this frame's present channels (gated ones included, ν²/s capped
    /// at 25): what a bank of hypotheses weighs its members by.
    pub log_likelihood: f64,
    /// Outcome per channel, indexed like [`Channel::ALL`].
    pub channels: [ChannelOutcome; 4],
    /// Normalised innovation ν/√s per channel (0 when absent).
    pub normalized_innovation: [f64; 4],
    /// Where the gain came from.
    pub gain: GainMethod,
    /// CARE statistics when a CARE was solved.
    pub care: Option<CareStats>,
    /// False while heading is unobservable (thrust off or the swimmer too slow, model.md §4).
    pub heading_observable: bool,
    /// Scale of the process noise the next prediction uses (adaptive noise; 1 = as
    /// configured, above 1 while the innovations say the model is off).
    pub noise_scale: f64,
    /// Factor by which the covariance this frame's prediction started from was faded
    /// (innovation-bias fading, [`AdaptiveNoiseConfig`]; 1 = not faded).
    pub fading: f64,
}

impl Estimate {
    /// Standard deviation of each state component (SI).
    pub fn std(&self) -> [f64; 6] {
        std::array::from_fn(|i| self.covariance[(i, i)].max(0.0).sqrt())
    }

    /// Heading wrapped to (−π, π].
    pub fn phi_wrapped(&self) -> f64 {
        wrap_angle(self.state[4])
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// Why a step was refused. The estimator's state is unchanged after any error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    /// An input value was NaN or infinite.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// The timestamp does not increase (a repeated time is allowed only for a channel not yet
    /// fused at that time).
    #[error("time {} s is not after the previous frame at {} s", crate::estimate::limits::Num(*t), crate::estimate::limits::Num(*last))]
    TimeNotIncreasing {
        /// The offending time.
        t: f64,
        /// The last accepted time.
        last: f64,
    },
    /// The gap to the previous frame exceeds the configured maximum.
    #[error("gap of {} s since the previous frame exceeds the maximum of {} s", crate::estimate::limits::Sig(*dt), crate::estimate::limits::Sig(*max))]
    GapTooLarge {
        /// The gap.
        dt: f64,
        /// The configured maximum.
        max: f64,
    },
    /// The step produced a non-finite or non-positive-definite result; it was discarded.
    #[error("numerical failure: {0}")]
    Numerical(&'static str),
    /// Invalid configuration.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A configuration field out of its range: `field` is its path in the estimator's
    /// configuration (`noise.sigma_pos`, `alpha`, `initial.x`, …; `noise` for a rule about
    /// several noise fields together), `message` what it must be.
    #[error("invalid configuration: {field} {message}")]
    InvalidField {
        /// Path of the field.
        field: &'static str,
        /// What is wrong, e.g. `must be positive (got -1)`.
        message: String,
    },
}

impl EstimateError {
    /// An [`EstimateError::InvalidField`].
    pub fn field(field: &'static str, message: impl Into<String>) -> Self {
        EstimateError::InvalidField {
            field,
            message: message.into(),
        }
    }
}

/// The estimator kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
#[schema(as = KindDto)]
pub enum EstimatorKind {
    /// Extended Kalman filter (baseline; the default).
    #[default]
    Ekf,
    /// State-dependent coefficient estimator (thesis).
    Sdc,
    /// Unscented Kalman filter.
    Ukf,
}

impl EstimatorKind {
    /// Lower-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            EstimatorKind::Ekf => "ekf",
            EstimatorKind::Sdc => "sdc",
            EstimatorKind::Ukf => "ukf",
        }
    }
}

/// A per-step state estimator (SI at the boundary).
pub trait Estimator {
    /// Fuses the frame `z` taken at time `t`, after applying `u` since the previous step.
    /// On error nothing changes.
    fn step(&mut self, t: f64, u: AppliedInput, z: &Measurement)
    -> Result<Estimate, EstimateError>;
    /// The latest estimate (the prior before the first step).
    fn latest(&self) -> Estimate;
    /// Which estimator this is.
    fn kind(&self) -> EstimatorKind;
}

/// Estimator configuration, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum EstimatorConfig {
    /// EKF.
    Ekf(EkfConfig),
    /// SDC estimator.
    Sdc(SdcConfig),
    /// Unscented Kalman filter.
    Ukf(UkfConfig),
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig::Ekf(EkfConfig::default())
    }
}

impl EstimatorConfig {
    /// The kind.
    pub fn kind(&self) -> EstimatorKind {
        match self {
            EstimatorConfig::Ekf(_) => EstimatorKind::Ekf,
            EstimatorConfig::Sdc(_) => EstimatorKind::Sdc,
            EstimatorConfig::Ukf(_) => EstimatorKind::Ukf,
        }
    }

    /// The same configuration with online calibration off.
    pub fn without_calibration(&self) -> Self {
        let mut c = self.clone();
        match &mut c {
            EstimatorConfig::Ekf(e) => e.calibration = CalibrationConfig::OFF,
            EstimatorConfig::Sdc(s) => s.calibration = CalibrationConfig::OFF,
            EstimatorConfig::Ukf(u) => u.calibration = CalibrationConfig::OFF,
        }
        c
    }

    /// The same configuration with the moving-horizon refinement `r`.
    pub fn with_refinement(&self, r: calibration::RefinementConfig) -> Self {
        let mut c = self.clone();
        match &mut c {
            EstimatorConfig::Ekf(e) => e.calibration.refinement = r,
            EstimatorConfig::Sdc(s) => s.calibration.refinement = r,
            EstimatorConfig::Ukf(u) => u.calibration.refinement = r,
        }
        c
    }

    /// The shared filter settings of this configuration.
    pub fn filter(&self) -> &FilterConfig {
        match self {
            EstimatorConfig::Ekf(e) => &e.filter,
            EstimatorConfig::Sdc(s) => &s.filter,
            EstimatorConfig::Ukf(u) => &u.filter,
        }
    }

    /// Validates every field of the configuration.
    pub fn validate(&self) -> Result<(), EstimateError> {
        match self {
            EstimatorConfig::Ekf(e) => e.validate(),
            EstimatorConfig::Sdc(s) => s.validate(),
            EstimatorConfig::Ukf(u) => u.validate(),
        }
    }

    /// The heading bank settings of this configuration.
    pub fn heading_bank(&self) -> &HeadingBankConfig {
        match self {
            EstimatorConfig::Ekf(e) => &e.heading_bank,
            EstimatorConfig::Sdc(s) => &s.heading_bank,
            EstimatorConfig::Ukf(u) => &u.heading_bank,
        }
    }

    /// Builds the estimator: a [`HeadingBank`] of this kind when the heading prior is
    /// uninformative (σ_φ ≥ [`bank::BANK_SIGMA_PHI`]), else a single filter.
    pub fn build(
        &self,
        params: &SwimmerParams,
        init: &InitialState,
    ) -> Result<AnyEstimator, EstimateError> {
        let bank = *self.heading_bank();
        bank.validate()?;
        if init.sigma_phi >= bank::BANK_SIGMA_PHI {
            let n = bank.hypotheses;
            let mut members = Vec::with_capacity(n as usize);
            for k in 0..n {
                let member_init = InitialState {
                    phi: wrap_angle(init.phi + std::f64::consts::TAU * f64::from(k) / f64::from(n)),
                    sigma_phi: std::f64::consts::PI / f64::from(n),
                    ..*init
                };
                let mut member = self.build_single(params, &member_init)?;
                // One refinement runs, on the survivor, once the bank collapses.
                if let Some(f) = member.filter_mut() {
                    f.set_refining(false);
                }
                members.push(member);
            }
            return Ok(AnyEstimator::Bank(Box::new(HeadingBank::new(
                bank, members,
            ))));
        }
        self.build_single(params, init)
    }

    /// Builds one filter of this kind at the prior `init` (no bank).
    pub fn build_single(
        &self,
        params: &SwimmerParams,
        init: &InitialState,
    ) -> Result<AnyEstimator, EstimateError> {
        Ok(match self {
            EstimatorConfig::Ekf(c) => AnyEstimator::Ekf(Ekf::new(params, c, init)?),
            EstimatorConfig::Sdc(c) => {
                AnyEstimator::Sdc(Box::new(SdcEstimator::new(params, c, init)?))
            }
            EstimatorConfig::Ukf(c) => AnyEstimator::Ukf(Box::new(Ukf::new(params, c, init)?)),
        })
    }
}

/// Either estimator, without dynamic dispatch.
// The EKF (~1 KiB) stays inline; the SDC estimator is boxed because its CARE warm start makes
// it larger still. Both are allocated once per session, never per step.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum AnyEstimator {
    /// EKF.
    Ekf(Ekf),
    /// SDC estimator (boxed: it carries the CARE warm start).
    Sdc(Box<SdcEstimator>),
    /// Unscented Kalman filter.
    Ukf(Box<Ukf>),
    /// A bank of heading hypotheses of one kind, until it collapses to one of them.
    Bank(Box<HeadingBank>),
}

impl AnyEstimator {
    /// Replaces the SDC weights (see [`SdcEstimator::set_rho`]); `false` (nothing changed)
    /// for the EKF, which has none.
    pub fn set_rho(&mut self, rho: crate::model::sdc::Rho) -> bool {
        match self {
            AnyEstimator::Ekf(_) | AnyEstimator::Ukf(_) => false,
            AnyEstimator::Sdc(e) => {
                e.set_rho(rho);
                true
            }
            AnyEstimator::Bank(b) => b.set_rho(rho),
        }
    }
}

impl AnyEstimator {
    /// The single filter behind this estimator; `None` while a bank holds several.
    pub fn filter_mut(&mut self) -> Option<&mut filter::Filter> {
        match self {
            AnyEstimator::Ekf(e) => Some(e.filter_mut()),
            AnyEstimator::Sdc(e) => Some(e.filter_mut()),
            AnyEstimator::Ukf(e) => Some(e.filter_mut()),
            AnyEstimator::Bank(b) => b.single_mut(),
        }
    }
}

impl Estimator for AnyEstimator {
    fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Estimate, EstimateError> {
        match self {
            AnyEstimator::Ekf(e) => e.step(t, u, z),
            AnyEstimator::Sdc(e) => e.step(t, u, z),
            AnyEstimator::Ukf(e) => e.step(t, u, z),
            AnyEstimator::Bank(b) => b.step(t, u, z),
        }
    }
    fn latest(&self) -> Estimate {
        match self {
            AnyEstimator::Ekf(e) => e.latest(),
            AnyEstimator::Sdc(e) => e.latest(),
            AnyEstimator::Ukf(e) => e.latest(),
            AnyEstimator::Bank(b) => b.latest(),
        }
    }
    fn kind(&self) -> EstimatorKind {
        match self {
            AnyEstimator::Ekf(_) => EstimatorKind::Ekf,
            AnyEstimator::Sdc(_) => EstimatorKind::Sdc,
            AnyEstimator::Ukf(_) => EstimatorKind::Ukf,
            AnyEstimator::Bank(b) => b.kind(),
        }
    }
}

#[cfg(test)]
mod tests;

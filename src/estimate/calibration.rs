//! Online calibration: joint estimation of the swimmer's state and the gains by which the real
//! tank differs from the model (estimation-under-mismatch notes, "Online calibration").
//!
//! The filter's state is augmented with θ = ln k for up to four gains:
//! - `thrust`: the plant's thrust is k_F · F (F the thrust the lab believes it applied);
//! - `torque`: the plant's torque is k_τ · τ;
//! - `drag`: the translational drag is k_D · (Xv1, Yv2);
//! - `friction`: the Coulomb friction is k_f · (Ffr1, Ffr2, Ffr3).
//!
//! Each θ is a random walk, `θ̇ = w`, `E[w²] = rate²`. The gain is estimated as its
//! logarithm so that it cannot change sign: (φ, k_F) and (φ + π, −k_F) explain the positions
//! equally well, and a heading search must not settle on the mirror.
//!
//! **Observability from positions alone** (proved in this module's tests on the linearisation):
//! at constant thrust in steady straight motion the speed fixes only
//! (k_F F − k_f Ffr1)/(k_D Xv1), so thrust, drag and friction scales are confounded (a
//! two-dimensional unobservable subspace when all three are estimated); only transients
//! (start, stop, turns, through m/Xv1 ≈ 0.11 s) separate them. Thrust and torque gains alone
//! are observable on any run that moves and turns, so they are the default; drag and friction
//! are options for runs with rich transients.

use nalgebra::{SMatrix, SVector};
use serde::{Deserialize, Serialize};

use super::EstimateError;
use crate::model::{GeneralizedForce, Plant, State, body_velocity, dynamics::friction_term};

/// Number of calibration parameters the filter can carry.
pub const N_CAL: usize = 4;
/// Dimension of the augmented state [x, ẋ, y, ẏ, φ, φ̇, θ_F, θ_τ, θ_D, θ_f].
pub const N_AUG: usize = 6 + N_CAL;

/// Augmented state covariance (kinematic block first, then the calibration block).
pub type AugCov = SMatrix<f64, N_AUG, N_AUG>;
/// Augmented state [q, θ] (or a column of an [`AugCov`]).
pub type AugState = SVector<f64, N_AUG>;
/// Log-gains θ = ln k, indexed by [`Gain`].
pub type LogGains = SVector<f64, N_CAL>;
/// Sensitivity of the kinematic state's derivative to the log-gains, ∂f/∂θ.
pub type GainSensitivity = SMatrix<f64, 6, N_CAL>;

/// The indices of the augmented state in use, ascending: the six kinematic states and the
/// calibrated gains. The others are decoupled unit placeholders (see `filter::Belief`), which
/// a propagation or an update leaves exactly as they are, so loops may skip them.
#[derive(Debug, Clone, Copy)]
pub struct Included {
    idx: [usize; N_AUG],
    n: usize,
}

impl Included {
    /// The kinematic states and the gains `active`.
    pub fn new(active: &[bool; N_CAL]) -> Self {
        let mut idx = [0; N_AUG];
        let mut n = 0;
        for (i, slot) in (0..N_AUG).filter(|&i| i < 6 || active[i - 6]).zip(0..) {
            idx[slot] = i;
            n = slot + 1;
        }
        Included { idx, n }
    }

    /// The indices, ascending.
    pub fn indices(&self) -> &[usize] {
        &self.idx[..self.n]
    }

    /// One flag per augmented index.
    pub fn mask(&self) -> [bool; N_AUG] {
        let mut m = [false; N_AUG];
        for &i in self.indices() {
            m[i] = true;
        }
        m
    }
}

/// Largest |θ| = |ln k|: a gain is kept within [1/4, 4] of the model (a tank further off than
/// that needs a new model, not a calibration).
pub const MAX_LOG_GAIN: f64 = 1.386_294_361_119_890_6; // ln 4

/// The calibrated gains, in their order in the augmented state (index 6 + gain).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Gain {
    /// Thrust gain k_F.
    Thrust = 0,
    /// Torque gain k_τ.
    Torque = 1,
    /// Translational drag scale k_D.
    Drag = 2,
    /// Coulomb friction scale k_f.
    Friction = 3,
}

impl Gain {
    /// All gains, in state order.
    pub const ALL: [Gain; N_CAL] = [Gain::Thrust, Gain::Torque, Gain::Drag, Gain::Friction];

    /// Index of θ in the augmented state.
    pub const fn state_index(self) -> usize {
        6 + self as usize
    }

    /// Lower-case name (the configuration and reply field).
    pub const fn as_str(self) -> &'static str {
        match self {
            Gain::Thrust => "thrust",
            Gain::Torque => "torque",
            Gain::Drag => "drag",
            Gain::Friction => "friction",
        }
    }
}

/// Settings of one calibrated gain (the gain itself is dimensionless, 1 = the model).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GainConfig {
    /// Estimate this gain (default: true for thrust and torque, false for drag and friction;
    /// an object given for a gain turns it on unless it says `"enabled": false`).
    pub enabled: bool,
    /// Prior mean of the gain (default 1), in [0.25, 4].
    #[schema(minimum = 0.25, maximum = 4.0)]
    pub initial: f64,
    /// Prior σ of ln(gain) (default 0.2, i.e. about 20 %), in (0, 1].
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub prior_sigma: f64,
    /// Random-walk rate of ln(gain), 1/√s (default 1e-3: 0.5 % drift over 30 s), in [0, 0.1].
    #[schema(minimum = 0.0, maximum = 0.1)]
    pub rate: f64,
}

impl Default for GainConfig {
    fn default() -> Self {
        GainConfig {
            enabled: true,
            initial: 1.0,
            prior_sigma: 0.2,
            rate: 1e-3,
        }
    }
}

impl GainConfig {
    /// The same settings, switched off.
    pub const fn off() -> Self {
        GainConfig {
            enabled: false,
            initial: 1.0,
            prior_sigma: 0.2,
            rate: 1e-3,
        }
    }
}

/// Configuration paths of each gain's fields, in [`Gain`] order (errors carry `&'static str`).
const FIELDS: [[&str; 3]; N_CAL] = [
    [
        "calibration.thrust.initial",
        "calibration.thrust.prior_sigma",
        "calibration.thrust.rate",
    ],
    [
        "calibration.torque.initial",
        "calibration.torque.prior_sigma",
        "calibration.torque.rate",
    ],
    [
        "calibration.drag.initial",
        "calibration.drag.prior_sigma",
        "calibration.drag.rate",
    ],
    [
        "calibration.friction.initial",
        "calibration.friction.prior_sigma",
        "calibration.friction.rate",
    ],
];

/// Online calibration settings (`estimator.calibration`). Default: thrust and torque gains on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Thrust gain k_F (plant thrust = k_F · F).
    pub thrust: GainConfig,
    /// Torque gain k_τ (plant torque = k_τ · τ).
    pub torque: GainConfig,
    /// Translational drag scale k_D (confounded with thrust at constant thrust; off by default).
    pub drag: GainConfig,
    /// Coulomb friction scale k_f (confounded with thrust at constant thrust; off by default).
    pub friction: GainConfig,
    /// White actuation uncertainty left once a gain is estimated, as a fraction of |F| (|τ|):
    /// replaces `filter.noise.thrust_noise` (`torque_noise`) while the thrust (torque) gain is
    /// calibrated, because the systematic part of that uncertainty is now a state (default
    /// 0.02, in [0, 1]).
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub residual_noise: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            thrust: GainConfig::default(),
            torque: GainConfig::default(),
            drag: GainConfig::off(),
            friction: GainConfig::off(),
            residual_noise: 0.02,
        }
    }
}

impl CalibrationConfig {
    /// No calibration at all: the filter behaves as the plain 6-state filter.
    pub const OFF: CalibrationConfig = CalibrationConfig {
        thrust: GainConfig::off(),
        torque: GainConfig::off(),
        drag: GainConfig::off(),
        friction: GainConfig::off(),
        residual_noise: 0.02,
    };

    /// The settings of `g`.
    pub fn gain(&self, g: Gain) -> &GainConfig {
        match g {
            Gain::Thrust => &self.thrust,
            Gain::Torque => &self.torque,
            Gain::Drag => &self.drag,
            Gain::Friction => &self.friction,
        }
    }

    /// Which gains are estimated, in state order.
    pub fn active(&self) -> [bool; N_CAL] {
        Gain::ALL.map(|g| self.gain(g).enabled)
    }

    /// Validates every field; errors name `calibration.<gain>.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        if !(self.residual_noise.is_finite() && (0.0..=1.0).contains(&self.residual_noise)) {
            return Err(EstimateError::field(
                "calibration.residual_noise",
                format!("must be in [0, 1] (got {})", short(self.residual_noise)),
            ));
        }
        for g in Gain::ALL {
            let c = self.gain(g);
            let [f_initial, f_prior, f_rate] = FIELDS[g as usize];
            if !(c.initial.is_finite() && (0.25..=4.0).contains(&c.initial)) {
                return Err(EstimateError::field(
                    f_initial,
                    format!("must be in [0.25, 4] (got {})", short(c.initial)),
                ));
            }
            if !(c.prior_sigma.is_finite() && c.prior_sigma > 0.0 && c.prior_sigma <= 1.0) {
                return Err(EstimateError::field(
                    f_prior,
                    format!("must be in (0, 1] (got {})", short(c.prior_sigma)),
                ));
            }
            if !(c.rate.is_finite() && (0.0..=0.1).contains(&c.rate)) {
                return Err(EstimateError::field(
                    f_rate,
                    format!("must be in [0, 0.1] 1/√s (got {})", short(c.rate)),
                ));
            }
        }
        Ok(())
    }

    /// Prior log-gains and their variances (inactive gains: θ = 0 with a unit placeholder
    /// variance that never couples to anything).
    pub fn prior(&self) -> (LogGains, [f64; N_CAL]) {
        let mut theta = LogGains::zeros();
        let mut var = [1.0; N_CAL];
        for g in Gain::ALL {
            let c = self.gain(g);
            if c.enabled {
                theta[g as usize] = c.initial.ln();
                var[g as usize] = c.prior_sigma * c.prior_sigma;
            }
        }
        (theta, var)
    }
}

/// A number in a message: 6 significant digits, never three hundred.
pub(crate) fn short(v: f64) -> String {
    if v.is_finite() && v != 0.0 && !(1e-4..1e6).contains(&v.abs()) {
        format!("{v:.5e}")
    } else {
        format!("{}", (v * 1e6).round() / 1e6)
    }
}

/// The command to send for a wanted generalised force once the actuator is calibrated: the
/// plant delivers k_F·F and k_τ·τ, so ask for F/k_F and τ/k_τ (unchanged without calibration).
/// Without this a controller steering an exact plant fights the estimator's transient gain
/// errors (a closed-loop figure-8 run lost its heading, 0.49 rad, until commands were
/// compensated).
pub fn command_for(
    wanted: GeneralizedForce,
    cal: Option<&CalibrationEstimate>,
) -> GeneralizedForce {
    let k = |g: Option<GainEstimate>| g.map_or(1.0, |g| g.value);
    match cal {
        Some(c) => GeneralizedForce::new(wanted.force / k(c.thrust), wanted.torque / k(c.torque)),
        None => wanted,
    }
}

/// The plant and input the filter predicts with under the log-gains `theta`: thrust and
/// torque scaled by k_F, k_τ, translational drag by k_D, friction by k_f.
#[inline]
pub fn effective(
    plant: &Plant,
    u: GeneralizedForce,
    theta: &LogGains,
) -> (Plant, GeneralizedForce) {
    let k = theta.map(f64::exp);
    let mut p = *plant;
    p.xv1 *= k[2];
    p.yv2 *= k[2];
    p.ffr = p.ffr.map(|f| f * k[3]);
    (p, GeneralizedForce::new(u.force * k[0], u.torque * k[1]))
}

/// ∂f/∂θ at (q, u) for the effective plant and input (columns of inactive gains are zero):
/// - θ_F: k_F F · [0, c, 0, s, 0, 0]/m;
/// - θ_τ: k_τ τ / I0 on φ̈;
/// - θ_D: the drag acceleration −R diag(Xv1, Yv2) v / m;
/// - θ_f: the friction term d(q) of model.md §2.1.
pub fn sensitivity(
    p: &Plant,
    q: &State,
    u: GeneralizedForce,
    active: &[bool; N_CAL],
) -> GainSensitivity {
    let mut g = GainSensitivity::zeros();
    let (s, c) = q[4].sin_cos();
    if active[0] {
        g[(1, 0)] = u.force * c / p.m;
        g[(3, 0)] = u.force * s / p.m;
    }
    if active[1] {
        g[(5, 1)] = u.torque / p.i0;
    }
    if active[2] {
        let (v1, v2) = body_velocity(q);
        let (d1, d2) = (-p.xv1 * v1, -p.yv2 * v2);
        g[(1, 2)] = (c * d1 - s * d2) / p.m;
        g[(3, 2)] = (s * d1 + c * d2) / p.m;
    }
    if active[3] {
        g.set_column(3, &friction_term(p, q));
    }
    g
}

/// The current calibration of a filter, as a reply shows it: per gain, its estimate and the σ
/// of ln(gain) (≈ the relative σ of the gain); gains not estimated are absent.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CalibrationEstimate {
    /// k_F and σ(ln k_F).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub thrust: Option<GainEstimate>,
    /// k_τ and σ(ln k_τ).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub torque: Option<GainEstimate>,
    /// k_D and σ(ln k_D).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drag: Option<GainEstimate>,
    /// k_f and σ(ln k_f).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub friction: Option<GainEstimate>,
}

/// One calibrated gain.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct GainEstimate {
    /// The gain (1 = the model as configured).
    pub value: f64,
    /// σ of ln(gain).
    pub sigma: f64,
}

impl CalibrationEstimate {
    /// From the log-gains, their covariance block and which gains are active.
    pub fn new(theta: &LogGains, p: &AugCov, active: &[bool; N_CAL]) -> Option<Self> {
        if !active.iter().any(|a| *a) {
            return None;
        }
        let at = |g: Gain| {
            let i = g as usize;
            active[i].then(|| GainEstimate {
                value: theta[i].exp(),
                sigma: p[(6 + i, 6 + i)].max(0.0).sqrt(),
            })
        };
        Some(CalibrationEstimate {
            thrust: at(Gain::Thrust),
            torque: at(Gain::Torque),
            drag: at(Gain::Drag),
            friction: at(Gain::Friction),
        })
    }

    /// The estimate of `g`, if it is calibrated.
    pub fn get(&self, g: Gain) -> Option<GainEstimate> {
        match g {
            Gain::Thrust => self.thrust,
            Gain::Torque => self.torque,
            Gain::Drag => self.drag,
            Gain::Friction => self.friction,
        }
    }
}

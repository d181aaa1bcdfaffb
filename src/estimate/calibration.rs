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
use crate::model::{
    GeneralizedForce, Plant, State, StateCov, body_velocity, dynamics::friction_term,
};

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
    /// Prior probability that the configured gains (each `initial`) are exact, in [0, 1)
    /// (default 0.2: a lab's calibration is rarely exact; 0 = off). The reply's state is the average of the calibrated posterior
    /// and the posterior given the configured gains, weighted by their posterior probabilities
    /// (`calibration.nominal_weight`, from the Savage–Dickey ratio): on a run the model
    /// explains, the reply does not pay for gains it need not learn; once the data say the
    /// gains are off, the weight falls to 0 and the reply is the calibrated posterior.
    #[schema(minimum = 0.0, exclusive_maximum = 1.0)]
    pub nominal_prior: f64,
    /// Moving-horizon refinement of the calibrated posterior ([`super::refine`]).
    pub refinement: RefinementConfig,
}

/// Moving-horizon refinement (`estimator.calibration.refinement`): every `every` frames, an
/// iterated extended Kalman smoother over the last `window` frames relinearises the filter
/// along its smoothed trajectory and replaces the posterior with the result. On by default
/// for the EKF and the UKF (off for the SDC estimator, where it measured worse), and only
/// while some gain is calibrated. Costs about 2 µs per window frame and iteration: at the
/// defaults 2.4 ms (EKF) to 2.7 ms (UKF) once every 90 frames (docs/benchmarks.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RefinementConfig {
    /// Refine (default true; false for `kind: "sdc"`).
    pub enabled: bool,
    /// Frames in the window (default 600, 20 s at 30 frames/s), in [30, 3000].
    #[schema(minimum = 30, maximum = 3000)]
    pub window: u32,
    /// Frames between refinements (default 90), in [1, 3000]; at most `window` are used.
    #[schema(minimum = 1, maximum = 3000)]
    pub every: u32,
    /// Smoother iterations per refinement (default 2), in [1, 10].
    #[schema(minimum = 1, maximum = 10)]
    pub iterations: u32,
}

impl Default for RefinementConfig {
    fn default() -> Self {
        RefinementConfig {
            enabled: true,
            window: 600,
            every: 90,
            iterations: 2,
        }
    }
}

impl RefinementConfig {
    /// Refinement off (the other settings at their defaults).
    pub const OFF: RefinementConfig = RefinementConfig {
        enabled: false,
        window: 600,
        every: 90,
        iterations: 2,
    };

    /// Frames between refinements: `every`, at most `window` (each window then starts at the
    /// previous refinement's posterior or later).
    pub fn period(&self) -> u32 {
        self.every.min(self.window)
    }

    /// Validates every field; errors name `calibration.refinement.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        if !(30..=3000).contains(&self.window) {
            return Err(EstimateError::field(
                "calibration.refinement.window",
                format!("must be in [30, 3000] frames (got {})", self.window),
            ));
        }
        if !(1..=3000).contains(&self.every) {
            return Err(EstimateError::field(
                "calibration.refinement.every",
                format!("must be in [1, 3000] frames (got {})", self.every),
            ));
        }
        if !(1..=10).contains(&self.iterations) {
            return Err(EstimateError::field(
                "calibration.refinement.iterations",
                format!("must be in [1, 10] (got {})", self.iterations),
            ));
        }
        Ok(())
    }
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            thrust: GainConfig::default(),
            torque: GainConfig::default(),
            drag: GainConfig::off(),
            friction: GainConfig::off(),
            residual_noise: 0.02,
            nominal_prior: 0.2,
            refinement: RefinementConfig::default(),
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
        nominal_prior: 0.0,
        refinement: RefinementConfig::OFF,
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

    /// The refinement as it runs: configured, and off while no gain is calibrated.
    pub fn refinement_in_force(&self) -> RefinementConfig {
        if self.active().iter().any(|a| *a) {
            self.refinement
        } else {
            RefinementConfig::OFF
        }
    }

    /// Which gains are estimated, in state order.
    pub fn active(&self) -> [bool; N_CAL] {
        Gain::ALL.map(|g| self.gain(g).enabled)
    }

    /// Validates every field; errors name `calibration.<gain>.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        self.refinement.validate()?;
        if !(self.residual_noise.is_finite() && (0.0..=1.0).contains(&self.residual_noise)) {
            return Err(EstimateError::field(
                "calibration.residual_noise",
                format!("must be in [0, 1] (got {})", short(self.residual_noise)),
            ));
        }
        if !(self.nominal_prior.is_finite() && (0.0..1.0).contains(&self.nominal_prior)) {
            return Err(EstimateError::field(
                "calibration.nominal_prior",
                format!("must be in [0, 1) (got {})", short(self.nominal_prior)),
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

/// The reply averaged over the models in which each calibrated gain either is exactly its
/// configured value θ₀ᵢ (`initial`) or is free (Bayesian model averaging with a
/// spike-and-slab prior: each gain exact with probability π = `nominal_prior`, independently).
/// The model M_S fixing the gains in S is the calibrated model M_∅ (the filter's posterior)
/// conditioned on θ_S = θ₀_S:
///
/// - its posterior is the Gaussian conditional x_S = x + P_{x,S} P_SS⁻¹ d_S,
///   P_S = P − P_{x,S} P_SS⁻¹ P_{S,x} (x the whole augmented state, d = θ₀ − θ̂); exact for a
///   linear-Gaussian model with constant gains;
/// - its Bayes factor against M_∅ is the Savage–Dickey ratio, the posterior density of θ_S at
///   θ₀_S over its prior density there: B_S = N(θ₀_S; θ̂_S, P_SS) / N(θ₀_S; θ₀_S, P_SS,prior);
/// - its weight is w_S ∝ π^|S| (1 − π)^(n−|S|) B_S over the 2ⁿ subsets of the n calibrated gains;
/// - the reply is the mixture's mean Σ w_S x_S and covariance Σ w_S (P_S + (x_S − x̄)(x_S − x̄)ᵀ),
///   kinematic state and gains alike, and each gain's weight is Σ_{S ∋ i} w_S.
///
/// Per gain rather than all-or-nothing, so that a thrust gain known to 0.3 % at its configured
/// value does not lend its evidence to a torque gain 3 σ off. State and gains are averaged
/// together so that a controller compensating its commands by the reported gains
/// ([`command_for`]) uses the gains its reported state assumes. The weights are a function of
/// the current posterior, not a running product: when the plant drifts off its configured
/// gains later, they fall as soon as the gains' posterior moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalAverage {
    /// Per gain (indexed by [`Gain`]), the posterior probability that it is exactly as
    /// configured (0 for gains not calibrated).
    pub weight: [f64; N_CAL],
    /// Averaged kinematic mean (internal units).
    pub q: State,
    /// Averaged kinematic covariance (internal units).
    pub p: StateCov,
    /// Averaged log-gains.
    pub theta: LogGains,
    /// Variance of each averaged log-gain.
    pub theta_var: LogGains,
}

/// A model whose weight is below this is left out of the average (it would move the reply by
/// less than a part in 10¹²); with every fixing model below it the reply is the calibrated
/// posterior exactly.
const NEGLIGIBLE_WEIGHT: f64 = 1e-12;

/// Number of subsets of the calibrated gains (models of [`NominalAverage`]).
const N_MODELS: usize = 1 << N_CAL;

/// M_S's conditioning (see [`NominalAverage`]) for S = `members` (augmented indices): the
/// Cholesky factor L of P_SS and z = L⁻¹ d_S. Sizes are at most [`N_CAL`]; loops run over
/// the members only, so the default two gains cost a 1 × 1 or 2 × 2 factorisation.
#[derive(Debug, Clone, Copy)]
struct Fixing {
    k: usize,
    members: [usize; N_CAL],
    l: [[f64; N_CAL]; N_CAL],
    z: [f64; N_CAL],
}

impl Fixing {
    /// `None` when P_SS is not positive definite.
    fn new(members: &[usize], theta0: &LogGains, theta: &LogGains, p: &AugCov) -> Option<Self> {
        let k = members.len();
        let mut f = Fixing {
            k,
            members: [0; N_CAL],
            l: [[0.0; N_CAL]; N_CAL],
            z: [0.0; N_CAL],
        };
        f.members[..k].copy_from_slice(members);
        for i in 0..k {
            for j in 0..=i {
                let mut v = p[(members[i], members[j])];
                for r in 0..j {
                    v -= f.l[i][r] * f.l[j][r];
                }
                if i == j {
                    // Not positive (or NaN): no factor.
                    if v.is_nan() || v <= 0.0 {
                        return None;
                    }
                    f.l[i][i] = v.sqrt();
                } else {
                    f.l[i][j] = v / f.l[j][j];
                }
            }
            let mut v = theta0[members[i] - 6] - theta[members[i] - 6];
            for r in 0..i {
                v -= f.l[i][r] * f.z[r];
            }
            f.z[i] = v / f.l[i][i];
        }
        Some(f)
    }

    /// ln B_S: −½ d_Sᵀ P_SS⁻¹ d_S − ½ ln det P_SS + ½ ln det P_SS,prior.
    fn ln_bayes_factor(&self, prior_var: &[f64; N_CAL]) -> f64 {
        let mut v = 0.0;
        for i in 0..self.k {
            v += -0.5 * self.z[i] * self.z[i] - self.l[i][i].ln()
                + 0.5 * prior_var[self.members[i] - 6].ln();
        }
        v
    }

    /// Y = L⁻¹ P_{S,c} for the augmented columns `cols`: M_S's shift of component c is
    /// Σ_r Y[r][c] z[r] and its covariance loses Σ_r Y[r][a] Y[r][b].
    fn y(&self, p: &AugCov, cols: &[usize]) -> [[f64; N_AUG]; N_CAL] {
        let mut y = [[0.0; N_AUG]; N_CAL];
        for i in 0..self.k {
            for (c, &col) in cols.iter().enumerate() {
                let done: f64 = (0..i).map(|r| self.l[i][r] * y[r][c]).sum();
                y[i][c] = (p[(self.members[i], col)] - done) / self.l[i][i];
            }
        }
        y
    }
}

/// M_S's posterior alone (see [`NominalAverage`]): what a filter with the gains in S fixed at
/// their configured values would report, and its log Bayes factor against the calibrated model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalPosterior {
    /// ln B_S, B_S = p(data | M_S) / p(data | M_∅) (Savage–Dickey).
    pub ln_bayes_factor: f64,
    /// Kinematic mean (internal units).
    pub q: State,
    /// Kinematic covariance (internal units).
    pub p: StateCov,
}

impl CalibrationConfig {
    /// [`NominalPosterior`] of the model fixing every calibrated gain, from the calibrated
    /// posterior (q, θ, P); `None` when no gain is calibrated or the gains' block is not
    /// positive definite (never after an accepted step).
    pub fn nominal_posterior(
        &self,
        q: &State,
        theta: &LogGains,
        p: &AugCov,
    ) -> Option<NominalPosterior> {
        // The kinematic states, then the calibrated gains (augmented indices).
        let included = Included::new(&self.active());
        let (kinematic, gains) = included.indices().split_at(6);
        let n = gains.len();
        if n == 0 {
            return None;
        }
        let (theta0, prior_var) = self.prior();
        let f = Fixing::new(gains, &theta0, theta, p)?;
        let y = f.y(p, kinematic);
        let mut q0 = *q;
        let mut p0 = p.fixed_view::<6, 6>(0, 0).into_owned();
        for a in 0..6 {
            q0[a] += (0..n).map(|r| y[r][a] * f.z[r]).sum::<f64>();
            for b in 0..6 {
                p0[(a, b)] -= (0..n).map(|r| y[r][a] * y[r][b]).sum::<f64>();
            }
        }
        Some(NominalPosterior {
            ln_bayes_factor: f.ln_bayes_factor(&prior_var),
            q: q0,
            p: p0,
        })
    }

    /// [`NominalAverage`] of the calibrated posterior (q, θ, P); `None` when off
    /// (`nominal_prior` 0 or no gain calibrated) or when the gains' block is not positive
    /// definite (never after an accepted step).
    pub fn nominal_average(
        &self,
        q: &State,
        theta: &LogGains,
        p: &AugCov,
    ) -> Option<NominalAverage> {
        // The reported columns: the kinematic states, then the calibrated gains.
        let included = Included::new(&self.active());
        let cols = included.indices();
        let gains = &cols[6..];
        let n = gains.len();
        if self.nominal_prior == 0.0 || n == 0 {
            return None;
        }
        let (theta0, prior_var) = self.prior();
        let models = 1usize << n;
        let (ln_pi, ln_free) = (self.nominal_prior.ln(), (1.0 - self.nominal_prior).ln());
        // Model m fixes the calibrated gains whose bit (in `gains` order) is set; model 0 is
        // the calibrated posterior itself (B = 1).
        let mut ln_w = [f64::NEG_INFINITY; N_MODELS];
        let mut fixings = [None; N_MODELS];
        ln_w[0] = n as f64 * ln_free;
        for m in 1..models {
            let mut members = [0; N_CAL];
            let mut k = 0;
            for (j, g) in gains.iter().enumerate() {
                if m & (1 << j) != 0 {
                    members[k] = *g;
                    k += 1;
                }
            }
            let f = Fixing::new(&members[..k], &theta0, theta, p)?;
            ln_w[m] = k as f64 * ln_pi + (n - k) as f64 * ln_free + f.ln_bayes_factor(&prior_var);
            fixings[m] = Some(f);
        }
        let top = ln_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut w = ln_w.map(|l| (l - top).exp());
        let total: f64 = w.iter().sum();
        // Never after an accepted step (its posterior is finite and positive definite); the
        // reply then falls back to the calibrated posterior rather than a NaN.
        if !total.is_finite() {
            return None;
        }
        for wi in &mut w {
            *wi /= total;
        }
        let mut weight = [0.0; N_CAL];
        for (j, g) in gains.iter().enumerate() {
            weight[*g - 6] = (0..models)
                .filter(|m| m & (1 << j) != 0)
                .map(|m| w[m])
                .sum();
        }
        let p_qq = p.fixed_view::<6, 6>(0, 0).into_owned();
        let p_tt = p.fixed_view::<N_CAL, N_CAL>(6, 6).diagonal();
        if (1..models).all(|m| w[m] <= NEGLIGIBLE_WEIGHT) {
            return Some(NominalAverage {
                weight,
                q: *q,
                p: p_qq,
                theta: *theta,
                theta_var: p_tt,
            });
        }
        let nc = cols.len();
        // Per model its shift; over the models Σ w (loss of covariance).
        let mut shifts = [[0.0; N_AUG]; N_MODELS];
        let mut mean = [0.0; N_AUG];
        let mut loss = [[0.0; N_AUG]; N_AUG];
        for m in (1..models).filter(|&m| w[m] > NEGLIGIBLE_WEIGHT) {
            let Some(f) = &fixings[m] else { continue };
            let y = f.y(p, cols);
            for c in 0..nc {
                let shift: f64 = (0..f.k).map(|r| y[r][c] * f.z[r]).sum();
                shifts[m][c] = shift;
                mean[c] += w[m] * shift;
            }
            // The kinematic block in full (upper triangle), the gains' diagonal only.
            for a in 0..nc {
                let to = if a < 6 { 6 } else { a + 1 };
                for b in a..to {
                    let v: f64 = (0..f.k).map(|r| y[r][a] * y[r][b]).sum();
                    loss[a][b] += w[m] * v;
                }
            }
        }
        let spread = |a: usize, b: usize| -> f64 {
            (0..models)
                .filter(|&m| m == 0 || w[m] > NEGLIGIBLE_WEIGHT)
                .map(|m| w[m] * (shifts[m][a] - mean[a]) * (shifts[m][b] - mean[b]))
                .sum()
        };
        let mut pk = p_qq;
        for a in 0..6 {
            for b in a..6 {
                let v = p_qq[(a, b)] - loss[a][b] + spread(a, b);
                pk[(a, b)] = v;
                pk[(b, a)] = v;
            }
        }
        let mut q_avg = *q;
        for a in 0..6 {
            q_avg[a] += mean[a];
        }
        let mut theta_avg = *theta;
        let mut theta_var = p_tt;
        for (j, g) in gains.iter().enumerate() {
            let (c, i) = (6 + j, g - 6);
            theta_avg[i] += mean[c];
            theta_var[i] = (p_tt[i] - loss[c][c] + spread(c, c)).max(0.0);
        }
        Some(NominalAverage {
            weight,
            q: q_avg,
            p: pk,
            theta: theta_avg,
            theta_var,
        })
    }
}

/// The current calibration of a filter, as a reply shows it: per gain, its estimate and the σ
/// of ln(gain) (≈ the relative σ of the gain), averaged over the calibrated model and the
/// configured gains ([`NominalAverage`]); gains not estimated are absent.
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
    /// Posterior probability that this gain is exactly as configured (`initial`):
    /// `nominal_prior` updated by the data, 0 when that averaging is off. The reply's state,
    /// covariance and gains are averaged over the gains' being as configured or not by these
    /// weights (docs/science.md, "Averaging over the configured gains").
    #[serde(default)]
    #[schema(minimum = 0.0, maximum = 1.0)]
    pub nominal_weight: f64,
}

impl CalibrationEstimate {
    /// From the log-gains, their variances, which gains are active and each gain's weight of
    /// being as configured ([`NominalAverage`]).
    pub fn new(
        theta: &LogGains,
        theta_var: &LogGains,
        active: &[bool; N_CAL],
        nominal_weight: &[f64; N_CAL],
    ) -> Option<Self> {
        if !active.iter().any(|a| *a) {
            return None;
        }
        let at = |g: Gain| {
            let i = g as usize;
            active[i].then(|| GainEstimate {
                value: theta[i].exp(),
                sigma: theta_var[i].max(0.0).sqrt(),
                nominal_weight: nominal_weight[i],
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A posterior as a filter would hold it: SPD over the kinematic states and the gains
    /// `on`, unit uncoupled placeholders elsewhere, θ within a few σ of θ₀.
    fn posterior(cfg: &CalibrationConfig, seed: u64) -> (State, LogGains, AugCov) {
        let mut rng = crate::sim::rng::Rng::new(seed);
        let included = Included::new(&cfg.active());
        let idx = included.indices();
        let a = DMatrix::<f64>::from_fn(idx.len(), idx.len(), |_, _| rng.normal());
        let spd = &a * a.transpose() * 0.05 + DMatrix::<f64>::identity(idx.len(), idx.len()) * 1e-3;
        let mut p = AugCov::identity();
        for (i, &r) in idx.iter().enumerate() {
            for (j, &c) in idx.iter().enumerate() {
                p[(r, c)] = spd[(i, j)];
            }
        }
        let (theta0, _) = cfg.prior();
        let mut theta = theta0;
        for g in 0..N_CAL {
            if cfg.active()[g] {
                theta[g] += 1.5 * p[(6 + g, 6 + g)].sqrt() * rng.normal();
            }
        }
        (State::from_fn(|_, _| rng.normal()), theta, p)
    }

    /// The same average by brute force, with dynamic matrices over the whole augmented state.
    fn brute_force(
        cfg: &CalibrationConfig,
        q: &State,
        theta: &LogGains,
        p: &AugCov,
    ) -> NominalAverage {
        let (theta0, prior_var) = cfg.prior();
        let gains: Vec<usize> = (0..N_CAL).filter(|&g| cfg.active()[g]).collect();
        let n = gains.len();
        let pi = cfg.nominal_prior;
        let mut x = DVector::<f64>::zeros(N_AUG);
        x.rows_mut(0, 6).copy_from(q);
        x.rows_mut(6, N_CAL).copy_from(theta);
        let pd = DMatrix::<f64>::from_fn(N_AUG, N_AUG, |i, j| p[(i, j)]);
        let mut models = Vec::new();
        for m in 0..(1usize << n) {
            let s: Vec<usize> = (0..n)
                .filter(|j| m & (1 << j) != 0)
                .map(|j| 6 + gains[j])
                .collect();
            let k = s.len();
            let pss = DMatrix::<f64>::from_fn(k, k, |i, j| pd[(s[i], s[j])]);
            let pxs = DMatrix::<f64>::from_fn(N_AUG, k, |i, j| pd[(i, s[j])]);
            let d = DVector::<f64>::from_fn(k, |i, _| theta0[s[i] - 6] - theta[s[i] - 6]);
            let inv = pss.clone().try_inverse().unwrap();
            let xs = &x + &pxs * &inv * &d;
            let ps = &pd - &pxs * &inv * pxs.transpose();
            let ln_b = -0.5 * (d.transpose() * &inv * &d)[0] - 0.5 * pss.determinant().ln()
                + 0.5 * s.iter().map(|&i| prior_var[i - 6].ln()).sum::<f64>();
            let prior = (k as f64) * pi.ln() + ((n - k) as f64) * (1.0 - pi).ln();
            models.push((m, prior + ln_b, xs, ps));
        }
        let top = models.iter().map(|m| m.1).fold(f64::NEG_INFINITY, f64::max);
        let total: f64 = models.iter().map(|m| (m.1 - top).exp()).sum();
        let w: Vec<f64> = models.iter().map(|m| (m.1 - top).exp() / total).collect();
        let mean = models
            .iter()
            .zip(&w)
            .fold(DVector::zeros(N_AUG), |acc, (m, w)| acc + &m.2 * *w);
        let cov = models
            .iter()
            .zip(&w)
            .fold(DMatrix::zeros(N_AUG, N_AUG), |acc, (m, w)| {
                let e = &m.2 - &mean;
                acc + (&m.3 + &e * e.transpose()) * *w
            });
        let mut weight = [0.0; N_CAL];
        for (j, &g) in gains.iter().enumerate() {
            weight[g] = models
                .iter()
                .zip(&w)
                .filter(|(m, _)| m.0 & (1 << j) != 0)
                .map(|(_, w)| w)
                .sum();
        }
        let mut theta_var = p.fixed_view::<N_CAL, N_CAL>(6, 6).diagonal();
        for &g in &gains {
            theta_var[g] = cov[(6 + g, 6 + g)];
        }
        NominalAverage {
            weight,
            q: State::from_fn(|i, _| mean[i]),
            p: StateCov::from_fn(|i, j| cov[(i, j)]),
            theta: LogGains::from_fn(|i, _| mean[6 + i]),
            theta_var,
        }
    }

    /// The hand-written average (loops over the calibrated gains only) equals the brute-force
    /// mixture for contiguous and scattered gain sets, its covariance is symmetric positive
    /// definite, and each gain fixed by every model has its configured value and no variance.
    #[test]
    fn the_average_over_the_configured_gains_is_the_mixture_of_the_conditioned_models() {
        let on = |thrust, torque, drag, friction| {
            let mut c = CalibrationConfig::default();
            for (g, e) in [
                (&mut c.thrust, thrust),
                (&mut c.torque, torque),
                (&mut c.drag, drag),
                (&mut c.friction, friction),
            ] {
                g.enabled = e;
            }
            c.friction.initial = 1.2;
            c.nominal_prior = 0.3;
            c
        };
        for (cfg, label) in [
            (on(true, true, false, false), "thrust + torque"),
            (on(true, false, false, true), "thrust + friction"),
            (on(true, true, true, true), "all four"),
        ] {
            for seed in 1..=5 {
                let (q, theta, p) = posterior(&cfg, seed);
                let got = cfg.nominal_average(&q, &theta, &p).unwrap();
                let want = brute_force(&cfg, &q, &theta, &p);
                let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * (1.0 + a.abs().max(b.abs()));
                for i in 0..N_CAL {
                    assert!(
                        close(got.weight[i], want.weight[i]),
                        "{label} {seed}: weight {i}"
                    );
                    assert!(close(got.theta[i], want.theta[i]), "{label} {seed}: θ {i}");
                    assert!(
                        close(got.theta_var[i], want.theta_var[i].max(0.0)),
                        "{label} {seed}: var θ {i}"
                    );
                }
                for i in 0..6 {
                    assert!(close(got.q[i], want.q[i]), "{label} {seed}: q {i}");
                    for j in 0..6 {
                        assert!(
                            close(got.p[(i, j)], want.p[(i, j)]),
                            "{label} {seed}: P {i} {j}"
                        );
                    }
                }
                assert_eq!(got.p, got.p.transpose());
                assert!(got.p.cholesky().is_some(), "{label} {seed}");
                assert!(got.weight.iter().all(|w| (0.0..=1.0).contains(w)));
            }
        }
        // A gain far off its configured value gets no weight; the reply is then the posterior.
        let cfg = on(true, true, false, false);
        let (q, mut theta, p) = posterior(&cfg, 9);
        theta[0] += 40.0 * p[(6, 6)].sqrt();
        theta[1] += 40.0 * p[(7, 7)].sqrt();
        let got = cfg.nominal_average(&q, &theta, &p).unwrap();
        assert!(
            got.weight[0] < 1e-12 && got.weight[1] < 1e-12,
            "{:?}",
            got.weight
        );
        assert_eq!((got.q, got.theta), (q, theta));
        // Off: no average at all.
        let off = CalibrationConfig {
            nominal_prior: 0.0,
            ..cfg
        };
        assert!(off.nominal_average(&q, &theta, &p).is_none());
    }
}

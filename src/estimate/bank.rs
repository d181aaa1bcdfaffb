//! Heading acquisition from an unknown start: a bank of heading hypotheses (a Gaussian sum,
//! Alspach & Sorenson 1972; PX4's EKF-GSF yaw estimator is the production pattern).
//!
//! When the heading prior is uninformative (`initial.sigma_phi` ≥ [`BANK_SIGMA_PHI`]), the
//! session runs `hypotheses` filters of its kind, started at headings spread evenly over the
//! circle around `initial.phi`, each with σ_φ = π/hypotheses (neighbours overlap at one σ).
//! Every frame each member steps on the same input and measurement, and its weight is
//! multiplied by the likelihood of its innovations (gated channels included: a wrong
//! hypothesis cannot escape its penalty by gating). Weights have a floor so that no member
//! dies of one bad frame. Once one member holds `collapse_weight` of the mass (after at least
//! [`MIN_FRAMES_BEFORE_COLLAPSE`] frames) the bank collapses to it and the session continues
//! as that single filter.
//!
//! Several neighbouring hypotheses converge onto the true heading together, so the collapse
//! counts the weight of every member within [`MERGE_RADIUS`] of the dominant one.
//!
//! Until then the reply is the dominant hypothesis (a physically consistent state a
//! controller can steer by, not an average of headings that may be π apart) with the mixture's
//! mean squared error about it as covariance: Σ w_k (P_k + (x_k − x̂)(x_k − x̂)ᵀ), heading
//! differences wrapped. So `std.phi` is honest (about 1.8 rad at the start) and
//! `heading_observable` is false. Calibration, NIS and channel outcomes are the dominant
//! member's.
//!
//! Heading is identified by the direction of motion under known thrust: the bank needs the
//! swimmer to move; while it coasts the weights stay where they are.

use serde::{Deserialize, Serialize};

use super::{
    AnyEstimator, AppliedInput, Estimate, EstimateError, Estimator, EstimatorKind, Measurement,
    wrap_angle,
};
use crate::model::StateCov;

/// A heading prior at least this wide (rad) starts a bank instead of a single filter.
pub const BANK_SIGMA_PHI: f64 = 1.0;

/// Frames a bank runs before it may collapse (1 s at 30 FPS): the first frames cannot tell
/// headings apart while the swimmer has hardly moved.
pub const MIN_FRAMES_BEFORE_COLLAPSE: u32 = 30;

/// Members whose heading is within this of the dominant one's (rad) count towards its weight
/// for the collapse.
pub const MERGE_RADIUS: f64 = 0.15;

/// Smallest weight a member keeps (its log): every hypothesis stays revivable.
const LOG_WEIGHT_FLOOR: f64 = -20.0;

/// Settings of the heading bank (`estimator.heading_bank`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct HeadingBankConfig {
    /// Hypotheses run while the heading is unknown, 2..=16 (default 8); used only when the
    /// heading prior's σ is at least 1 rad (or `initial.phi` is absent on the wire).
    #[schema(minimum = 2, maximum = 16)]
    pub hypotheses: u32,
    /// Weight one hypothesis must reach for the bank to collapse to it, in [0.5, 1)
    /// (default 0.99).
    #[schema(minimum = 0.5, exclusive_maximum = 1.0)]
    pub collapse_weight: f64,
}

impl Default for HeadingBankConfig {
    fn default() -> Self {
        HeadingBankConfig {
            hypotheses: 8,
            collapse_weight: 0.99,
        }
    }
}

impl HeadingBankConfig {
    /// Validates every field; errors name `heading_bank.<field>`.
    pub fn validate(&self) -> Result<(), EstimateError> {
        if !(2..=16).contains(&self.hypotheses) {
            return Err(EstimateError::field(
                "heading_bank.hypotheses",
                format!("must be in 2..=16 (got {})", self.hypotheses),
            ));
        }
        if !(self.collapse_weight.is_finite() && (0.5..1.0).contains(&self.collapse_weight)) {
            return Err(EstimateError::field(
                "heading_bank.collapse_weight",
                format!(
                    "must be in [0.5, 1) (got {})",
                    super::calibration::short(self.collapse_weight)
                ),
            ));
        }
        Ok(())
    }
}

/// A bank of heading hypotheses of one estimator kind (see the module docs).
#[derive(Debug, Clone)]
pub struct HeadingBank {
    cfg: HeadingBankConfig,
    /// Live members (never empty); after the collapse exactly one.
    members: Vec<AnyEstimator>,
    /// ln weight of each member, normalised so that the largest is 0.
    log_w: Vec<f64>,
    frames: u32,
    last: Estimate,
}

impl HeadingBank {
    /// A bank over `members` (started at their hypotheses), equal weights.
    pub fn new(cfg: HeadingBankConfig, members: Vec<AnyEstimator>) -> Self {
        assert!(!members.is_empty(), "a bank needs members");
        let n = members.len();
        let mut bank = HeadingBank {
            cfg,
            log_w: vec![0.0; n],
            last: members[0].latest(),
            members,
            frames: 0,
        };
        bank.last = bank.mixture(bank.members[0].latest());
        bank
    }

    /// True once the bank has collapsed to one filter.
    pub fn collapsed(&self) -> bool {
        self.members.len() == 1
    }

    /// The collapsed bank's filter.
    pub fn single_mut(&mut self) -> Option<&mut super::filter::Filter> {
        if self.collapsed() {
            self.members[0].filter_mut()
        } else {
            None
        }
    }

    /// Replaces the SDC weights of every member (`false` for an EKF bank).
    pub fn set_rho(&mut self, rho: crate::model::sdc::Rho) -> bool {
        let mut any = false;
        for m in &mut self.members {
            any |= m.set_rho(rho);
        }
        any
    }

    fn dominant(&self) -> usize {
        let mut best = 0;
        for (i, l) in self.log_w.iter().enumerate() {
            if *l > self.log_w[best] {
                best = i;
            }
        }
        best
    }

    /// The reply while the bank is open: the dominant hypothesis with the mixture's mean
    /// squared error about it.
    fn mixture(&self, dom_est: Estimate) -> Estimate {
        if self.collapsed() {
            return dom_est;
        }
        let total: f64 = self.log_w.iter().map(|l| l.exp()).sum();
        let mean = dom_est.state;
        let mut cov = StateCov::zeros();
        for (m, l) in self.members.iter().zip(&self.log_w) {
            let w = l.exp() / total;
            let e = m.latest();
            let mut d = e.state - mean;
            d[4] = wrap_angle(d[4]);
            cov += (e.covariance + d * d.transpose()) * w;
        }
        Estimate {
            state: mean,
            covariance: (cov + cov.transpose()) * 0.5,
            heading_observable: false,
            ..dom_est
        }
    }
}

impl Estimator for HeadingBank {
    fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Estimate, EstimateError> {
        // Every member shares time and inputs: the first one's verdict on the frame's
        // validity is every member's, and a refused frame changes nothing.
        let mut first_err = None;
        let mut ok = 0usize;
        for i in 0..self.members.len() {
            match self.members[i].step(t, u, z) {
                Ok(e) => {
                    ok += 1;
                    self.log_w[i] += e.log_likelihood;
                }
                Err(EstimateError::Numerical(m)) => {
                    // This hypothesis failed numerically (its state is unchanged): it loses
                    // all but the floor of its weight.
                    self.log_w[i] = f64::NEG_INFINITY;
                    first_err.get_or_insert(EstimateError::Numerical(m));
                }
                Err(e) if i == 0 => return Err(e),
                Err(e) => {
                    first_err.get_or_insert(e);
                    self.log_w[i] = f64::NEG_INFINITY;
                }
            }
        }
        if ok == 0 {
            return Err(first_err.unwrap_or(EstimateError::Numerical("heading bank")));
        }
        self.frames += 1;
        let max = self.log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for l in &mut self.log_w {
            *l = (*l - max).max(LOG_WEIGHT_FLOOR);
        }
        let dom = self.dominant();
        let total: f64 = self.log_w.iter().map(|l| l.exp()).sum();
        let phi_dom = self.members[dom].latest().state[4];
        let near: f64 = self
            .members
            .iter()
            .zip(&self.log_w)
            .filter(|(m, _)| wrap_angle(m.latest().state[4] - phi_dom).abs() <= MERGE_RADIUS)
            .map(|(_, l)| l.exp())
            .sum();
        if self.frames >= MIN_FRAMES_BEFORE_COLLAPSE && near / total >= self.cfg.collapse_weight {
            let collapsing = self.members.len() > 1;
            self.members.swap(0, dom);
            self.members.truncate(1);
            if collapsing && let Some(f) = self.members[0].filter_mut() {
                f.set_refining(true);
            }
            self.log_w.truncate(1);
            self.log_w[0] = 0.0;
            self.last = self.members[0].latest();
            return Ok(self.last);
        }
        let dom_est = self.members[dom].latest();
        self.last = self.mixture(dom_est);
        Ok(self.last)
    }

    fn latest(&self) -> Estimate {
        self.last
    }

    fn kind(&self) -> EstimatorKind {
        self.members[0].kind()
    }
}

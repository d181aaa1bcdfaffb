//! The SDC estimator (thesis §4.3, eq. 4.3.9–4.3.11 corrected per model.md §3).
//!
//! The mean is predicted with f(q̂, u) itself (4.3.9); the SDC combination
//! A(ρ, q̂) = Σρ_i A_i(q̂) (with the ε-blend of model.md §2.4) only shapes the gain, through P:
//! - [`SdcMode::Propagate`] (default, the SDC-KF of model.md §3.4.2):
//!   P⁻ = e^{2αΔt} Φ P Φᵀ + Q_d with Φ = e^{A(ρ,q̂)Δt};
//! - [`SdcMode::Care`] (the thesis's SDRE observer): P⁻ solves the filter-form CARE
//!   (A + αI) P + P (A + αI)ᵀ − c P Cᵀ S_c⁻¹ C P + Q_c = 0 with S_c = R Δt each frame,
//!   warm-started from the previous frame; when no verified stabilising solution exists
//!   (e.g. A1 alone leaves φ undetectable, model.md §2.3) the step falls back to propagation
//!   and says so ([`GainMethod::SdcCareFallback`]).

use super::calibration::{AugCov, sensitivity};
use super::filter::{Belief, Filter, Prior, StepInput, Transition};
use super::process::discretize;
use super::{
    AppliedInput, Estimate, EstimateError, Estimator, EstimatorKind, GainMethod, InitialState,
    Measurement, SdcConfig, SdcGain, SdcMode,
};
use super::{CareStats, Channel};
use crate::linalg::{CareError, CareMethod, CareOptions, solve_filter_care};
use crate::model::{GeneralizedForce, State, StateCov, SwimmerParams, jacobian, sdc};
use nalgebra::SMatrix;

/// The state-dependent coefficient estimator.
#[derive(Debug, Clone)]
pub struct SdcEstimator {
    filter: Filter,
    cfg: SdcConfig,
    /// Last verified CARE solution (warm start), internal units.
    care_warm: Option<StateCov>,
    /// Adaptive ρ: the factorisations' posterior weights after the last frame.
    rho_weights: [f64; 5],
}

impl SdcEstimator {
    /// A new SDC estimator at the prior `init`.
    pub fn new(
        params: &SwimmerParams,
        cfg: &SdcConfig,
        init: &InitialState,
    ) -> Result<Self, EstimateError> {
        cfg.validate()?;
        Ok(SdcEstimator {
            filter: Filter::new(params, &cfg.filter, &cfg.calibration, init)?,
            cfg: *cfg,
            care_warm: None,
            rho_weights: cfg.rho.weights(),
        })
    }

    /// The ρ the next frame's gain uses: the configured ρ, or with adaptive ρ the posterior
    /// weights mixed through the IMM transition (keep with `stay`, else jump uniformly).
    pub fn current_rho(&self) -> sdc::Rho {
        let a = &self.cfg.adaptive_rho;
        if !a.enabled {
            return self.cfg.rho;
        }
        let mixed = self.rho_weights.map(|w| a.stay * w + (1.0 - a.stay) / 5.0);
        sdc::Rho::normalised(mixed).unwrap_or(sdc::Rho::UNIFORM)
    }

    /// The configuration.
    pub fn config(&self) -> &SdcConfig {
        &self.cfg
    }

    /// The shared filter, mutable (for a refinement of its posterior).
    pub fn filter_mut(&mut self) -> &mut Filter {
        &mut self.filter
    }

    /// Replaces the SDC weights ρ, keeping the filter state (mean, covariance, time).
    ///
    /// ρ only shapes the gain matrix A(ρ, q̂) and hence P's propagation; the belief is
    /// untouched, so the next step continues from the current estimate. The CARE warm start
    /// (a solution for the old A) is dropped, so the next CARE step solves cold.
    pub fn set_rho(&mut self, rho: sdc::Rho) {
        self.cfg.rho = rho;
        self.rho_weights = rho.weights();
        self.care_warm = None;
    }

    /// The gain matrix A at q̂ (internal units).
    pub fn gain_matrix(&self, q: &State, u: GeneralizedForce) -> StateCov {
        self.view().gain_matrix(q, u)
    }

    fn view(&self) -> SdcPrior<'_> {
        SdcPrior {
            filter: &self.filter,
            cfg: &self.cfg,
            care_warm: self.care_warm.as_ref(),
        }
    }
}

/// The SDC estimator's prediction, over the shared filter and its own settings.
struct SdcPrior<'a> {
    filter: &'a Filter,
    cfg: &'a SdcConfig,
    care_warm: Option<&'a StateCov>,
}

impl SdcPrior<'_> {
    /// The gain matrix A at q̂ (internal units).
    fn gain_matrix(&self, q: &State, u: GeneralizedForce) -> StateCov {
        let (p, u) = self.filter.effective(u);
        match self.cfg.gain {
            SdcGain::Sdc => sdc::sdc_matrix(&p, q, &self.cfg.rho, self.cfg.eps_phi),
            SdcGain::Hybrid => sdc::hybrid_matrix(&p, q, &jacobian(&p, q, u)),
        }
    }

    /// P⁻ from the filter-form CARE (thesis 4.3.11 corrected, model.md §3.1):
    /// (A + αI) P + P (A + αI)ᵀ − c P Cᵀ S_c⁻¹ C P + Q_c = 0 with S_c = R Δt, C = positions.
    fn care_prior(
        &self,
        a: &StateCov,
        u: GeneralizedForce,
        dt: f64,
    ) -> Result<(StateCov, CareStats), CareError> {
        let mut c = SMatrix::<f64, 2, 6>::zeros();
        c[(0, 0)] = 1.0;
        c[(1, 2)] = 1.0;
        let r = self.filter.measurement_variance(Channel::X, dt);
        let s_inv =
            SMatrix::<f64, 2, 2>::identity() * (f64::from(self.cfg.riccati_factor) / (r * dt));
        let qc = StateCov::from_diagonal(&State::from(self.filter.process_noise(u).diag));
        let shifted = a + StateCov::identity() * self.cfg.alpha;
        let sol = solve_filter_care(
            &shifted,
            &c,
            &s_inv,
            &qc,
            self.care_warm,
            &CareOptions::default(),
        )?;
        let stats = CareStats {
            iterations: (sol.sign_iterations + sol.newton_steps) as u32,
            residual: sol.residual,
            warm: sol.method == CareMethod::NewtonKleinman,
        };
        Ok((sol.p, stats))
    }

    /// P⁻ = e^{2αΔt} Φ_a P Φ_aᵀ + Q_d with the augmented Φ_a = [[Φ, Γ], [0, I]]: Φ = e^{AΔt}
    /// of the SDC matrix, Γ = ∫₀^Δt e^{As} ds · ∂f/∂θ (the calibration columns are the
    /// Jacobian's: the gains enter f multiplicatively, which no SDC split of q changes).
    fn propagated(&self, a: &StateCov, u: GeneralizedForce, dt: f64) -> AugCov {
        let d = discretize(a, &self.filter.process_noise(u), dt);
        let post = self.filter.belief();
        let (plant, ue) = self.filter.effective(u);
        let g = sensitivity(&plant, &post.q, ue, self.filter.active_gains());
        let phi = Transition {
            phi: d.phi,
            gamma: d.integral * g,
        };
        let mut qd = AugCov::zeros();
        qd.fixed_view_mut::<6, 6>(0, 0).copy_from(&d.qd);
        for (i, v) in self.filter.calibration_noise(dt).into_iter().enumerate() {
            qd[(6 + i, 6 + i)] = v;
        }
        phi.propagate(&post.p, self.filter.active_gains()) * (2.0 * self.cfg.alpha * dt).exp() + qd
    }

    /// The CARE's 6×6 solution as the kinematic block of the augmented prior; the
    /// calibration block and its cross-covariances are propagated as in `propagated` (the
    /// CARE knows nothing of the gains). If the combination is not positive definite the
    /// cross-covariances are dropped for this frame.
    fn care_augmented(&self, p6: &StateCov, a: &StateCov, u: GeneralizedForce, dt: f64) -> AugCov {
        let mut p = self.propagated(a, u, dt);
        p.fixed_view_mut::<6, 6>(0, 0).copy_from(p6);
        if p.cholesky().is_none() {
            p.fixed_view_mut::<6, { super::calibration::N_CAL }>(0, 6)
                .fill(0.0);
            p.fixed_view_mut::<{ super::calibration::N_CAL }, 6>(6, 0)
                .fill(0.0);
        }
        p
    }

    /// ln p(z | factorisation i alone) for the five vertices ρ = e_i: the frame's position
    /// channels under the prior covariance each A_i would propagate around the predicted
    /// mean `q` (f's, the same for all). Channels absent in the frame do not count; with none, all are 0.
    fn vertex_log_likelihoods(&self, input: &StepInput, q: &State, z: &Measurement) -> [f64; 5] {
        let post = self.filter.belief();
        let (p, _) = self.filter.effective(input.u);
        let r = self.filter.measurement_variance(Channel::X, input.dt);
        std::array::from_fn(|i| {
            let a = sdc::sdc_matrix(&p, &post.q, &sdc::Rho::vertex(i), self.cfg.eps_phi);
            if a.iter().any(|v| !v.is_finite()) {
                return f64::NEG_INFINITY;
            }
            let pp = self.propagated(&a, input.u, input.dt);
            let mut ll = 0.0;
            let mut pk = pp;
            let mut qk = *q;
            // Sequential scalar factors of the joint density (exact for the joint Gaussian).
            for (value, j) in [(z.x, 0usize), (z.y, 2usize)] {
                let Some(v) = value else { continue };
                let s = pk[(j, j)] + r;
                let nu = v * crate::units::LENGTH - qk[j];
                ll -= 0.5 * ((nu * nu / s).min(25.0) + (std::f64::consts::TAU * s).ln());
                let col = pk.column(j).into_owned();
                let k = col / s;
                qk += k.fixed_rows::<6>(0) * nu;
                pk -= k * col.transpose();
            }
            ll
        })
    }

    /// The prior of one step (see the module docs for the two modes).
    fn prior(&self, input: &StepInput) -> Result<Prior, EstimateError> {
        let post = self.filter.belief();
        let a = self.gain_matrix(&post.q, input.u);
        if a.iter().any(|v| !v.is_finite()) {
            return Err(EstimateError::Numerical("non-finite SDC matrix"));
        }
        let q = self.filter.predict(input.u, input.dt, None).q;
        let belief = |p| Belief {
            q,
            theta: post.theta,
            p,
        };
        Ok(match self.cfg.mode {
            SdcMode::Propagate => Prior::new(
                belief(self.propagated(&a, input.u, input.dt)),
                GainMethod::SdcPropagated,
            ),
            SdcMode::Care => match self.care_prior(&a, input.u, input.dt) {
                Ok((p6, stats)) => Prior {
                    belief: belief(self.care_augmented(&p6, &a, input.u, input.dt)),
                    gain: GainMethod::SdcCare,
                    care: Some(stats),
                },
                Err(_) => Prior::new(
                    belief(self.propagated(&a, input.u, input.dt)),
                    GainMethod::SdcCareFallback,
                ),
            },
        })
    }
}

impl Estimator for SdcEstimator {
    fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Estimate, EstimateError> {
        let rho = self.current_rho();
        let cfg = SdcConfig { rho, ..self.cfg };
        let adaptive = self.cfg.adaptive_rho.enabled;
        let warm = self.care_warm.as_ref();
        // With adaptive ρ: ln p(positions | factorisation i's own prior) for each vertex.
        let mut vertex_ll = None;
        let (est, prior) = self.filter.step_with(t, u, z, |filter, input| {
            let view = SdcPrior {
                filter,
                cfg: &cfg,
                care_warm: warm,
            };
            let prior = view.prior(input)?;
            if adaptive {
                let q = prior.belief.q;
                vertex_ll = Some(view.vertex_log_likelihoods(input, &q, z));
            }
            Ok(prior)
        })?;
        if prior.gain == GainMethod::SdcCare {
            self.care_warm = Some(prior.belief.kinematic_cov());
        }
        if let Some(ll) = vertex_ll {
            let max = ll.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let floor = self.cfg.adaptive_rho.floor;
            let mixed = rho.weights();
            let post: [f64; 5] = std::array::from_fn(|i| mixed[i] * (ll[i] - max).exp());
            if let Some(r) = sdc::Rho::normalised(post) {
                let floored = r.weights().map(|w| w.max(floor));
                self.rho_weights = sdc::Rho::normalised(floored).map_or(mixed, |r| r.weights());
            }
        }
        Ok(est)
    }

    fn latest(&self) -> Estimate {
        self.filter.latest()
    }

    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Sdc
    }
}

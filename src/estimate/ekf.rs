//! The EKF baseline (model.md §4): covariance propagated with the analytic Jacobian
//! ∂f/∂q: Φ = e^{JΔt} from the same exponential Rosenbrock step that predicts the mean
//! ([`super::filter::Filter::predict`]).

use super::filter::{Belief, Filter, Prior};
use super::{
    AppliedInput, EkfConfig, Estimate, EstimateError, Estimator, EstimatorKind, GainMethod,
    InitialState, Measurement,
};
use crate::model::SwimmerParams;

/// Continuous–discrete extended Kalman filter on the swimmer model.
#[derive(Debug, Clone)]
pub struct Ekf {
    filter: Filter,
}

impl Ekf {
    /// A new EKF at the prior `init`.
    pub fn new(
        params: &SwimmerParams,
        cfg: &EkfConfig,
        init: &InitialState,
    ) -> Result<Self, EstimateError> {
        Ok(Ekf {
            filter: Filter::new(params, &cfg.filter, &cfg.calibration, init)?,
        })
    }

    /// The shared filter (posterior in internal units).
    pub fn filter(&self) -> &Filter {
        &self.filter
    }

    /// The shared filter, mutable (for a refinement of its posterior).
    pub fn filter_mut(&mut self) -> &mut Filter {
        &mut self.filter
    }
}

impl Estimator for Ekf {
    fn step(
        &mut self,
        t: f64,
        u: AppliedInput,
        z: &Measurement,
    ) -> Result<Estimate, EstimateError> {
        let (est, _) = self.filter.step_with(t, u, z, |f, input| {
            let post = f.belief();
            let noise = f.process_noise(input.u);
            let pred = f.predict(input.u, input.dt, Some(&noise));
            let p = pred.phi.propagate(&post.p, f.active_gains()) + pred.qd;
            let belief = Belief {
                q: pred.q,
                theta: post.theta,
                p,
            };
            Ok(Prior::new(belief, GainMethod::EkfJacobian))
        })?;
        Ok(est)
    }

    fn latest(&self) -> Estimate {
        self.filter.latest()
    }

    fn kind(&self) -> EstimatorKind {
        EstimatorKind::Ekf
    }
}

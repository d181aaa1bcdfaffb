//! Every core error as a problem: the one place where a failure of the core gets its problem
//! type, status, field and message. Handlers use `?` (or `.map_err(ApiError::from)`).
//!
//! Fields come from the errors' data, never from their messages. Where a core error names a
//! field relative to one part of the request, the handler adds the part:
//! `ApiError::from(e).under("controller.gains")`, `.under_qualified("swimmer")` when the
//! detail starts with the field's name too, `.context("reading the store")` for what the
//! service was doing.

use crate::estimate::limits::Num;
use axum::http::StatusCode;

use super::{ApiError, ProblemType, join_path};
use crate::control::ControlError;
use crate::data::DataError;
use crate::estimate::EstimateError;
use crate::estimate::robust::RobustError;
use crate::jobs::SubmitError;
use crate::model::ModelError;
use crate::model::sdc::RhoError;
use crate::session::command::ControlSetupError;
use crate::session::lease::LeaseError;
use crate::session::simulation::SimulationError;
use crate::session::{BatchError, CreateError, FrameError, ResetError, SessionError};
use crate::store::StoreError;
use crate::tuning::{BenchmarkError, TuningError};

/// The end of every message about a refused job submission.
const NO_JOB: &str = "no job was created";

fn invalid(detail: impl Into<String>, field: &str) -> ApiError {
    ApiError::new(ProblemType::InvalidField, detail, field)
}

/// A swimmer or input-switch parameter (`mass`, `friction[1]`). The detail starts with the
/// parameter's name, so the handler prefixes both: `.under_qualified("swimmer")` gives
/// `swimmer.mass must be positive (got -1)` about `swimmer.mass`.
impl From<ModelError> for ApiError {
    fn from(e: ModelError) -> Self {
        invalid(e.to_string(), e.field())
    }
}

/// ρ off the simplex, about `rho[i]` or `rho`.
impl From<RhoError> for ApiError {
    fn from(e: RhoError) -> Self {
        invalid(
            format!("{e} (rho must lie on the probability simplex)"),
            &e.field(),
        )
    }
}

/// A controller gain or reference parameter, relative to its part of `controller` (`k1`,
/// `radius`, `center` for either coordinate; the part itself when the reference as a whole
/// is infeasible): the handler adds the part, `.under("controller.gains")`.
impl From<ControlError> for ApiError {
    fn from(e: ControlError) -> Self {
        let field = match e.field() {
            Some(f) if f.starts_with("center.") => "center",
            Some(f) => f,
            None => "",
        };
        invalid(e.to_string(), field).with_root_field()
    }
}

/// A controller that cannot be built for the request's swimmer, with the paths of a session
/// request: `swimmer` for the plant derived from it, `controller.reference.<field>`,
/// `controller.switch.<field>`.
impl From<ControlSetupError> for ApiError {
    fn from(e: ControlSetupError) -> Self {
        match e {
            ControlSetupError::Plant(e) => invalid(e.to_string(), "swimmer"),
            ControlSetupError::Control(e) => ApiError::from(e).under("controller.reference"),
            ControlSetupError::Switch(e) => ApiError::from(e).under_qualified("controller.switch"),
        }
    }
}

/// An estimator, initial-state or robust setting, with the paths of a session request. The
/// core names the initial state `initial.<field>`, the robust wrapper `robust.<field>`, and the estimator's settings relative to the
/// kind's configuration (`noise.sigma_pos`, `alpha`, `calibration.rate`); any other estimator
/// error is about `estimator` as a whole.
impl From<EstimateError> for ApiError {
    fn from(e: EstimateError) -> Self {
        let field = match &e {
            EstimateError::InvalidField { field, .. } => match *field {
                f if f.starts_with("initial.") || f.starts_with("robust.") => f.to_string(),
                f @ ("eps_phi" | "alpha" | "riccati_factor") => format!("estimator.{f}"),
                f if f.starts_with("adaptive.") => format!("estimator.filter.{f}"),
                f if f.starts_with("calibration")
                    || f.starts_with("heading_bank")
                    || f.starts_with("sigma_points")
                    || f.starts_with("adaptive_rho") =>
                {
                    format!("estimator.{f}")
                }
                f => format!("estimator.filter.{f}"),
            },
            _ => "estimator".to_string(),
        };
        invalid(e.to_string(), &field)
    }
}

/// A refused frame (nothing changed), about the frame's field at fault.
impl From<FrameError> for ApiError {
    fn from(e: FrameError) -> Self {
        let refused = match &e {
            FrameError::Refused(r) => r,
            FrameError::Implausible(i) => return (*i).into(),
            FrameError::Unavailable(why) => {
                return ApiError::new(
                    ProblemType::StoreUnavailable,
                    format!("{why}; the frame was not fused, retry it"),
                    "",
                )
                .retry_after(1);
            }
        };
        let t = match refused {
            RobustError::TooLate { .. } => ProblemType::TimeNotIncreasing,
            RobustError::Estimate(e) => match e {
                EstimateError::NonFinite(_) => ProblemType::NonFinite,
                EstimateError::TimeNotIncreasing { .. } => ProblemType::TimeNotIncreasing,
                EstimateError::GapTooLarge { .. } => ProblemType::GapTooLarge,
                EstimateError::Numerical(_)
                | EstimateError::Config(_)
                | EstimateError::InvalidField { .. } => ProblemType::NumericalFailure,
            },
        };
        let detail = match refused {
            RobustError::TooLate { t, oldest } => format!(
                "time {} s is before the previous frame at {} s and outside the rewind \
                 window (robust.rewind_frames); the session is unchanged",
                Num(*t),
                Num(*oldest)
            ),
            _ => format!("{e}; the session is unchanged"),
        };
        ApiError::new(t, detail, e.field())
    }
}

/// A refused batch (nothing changed): the failing frame's problem, under `frames[i]`.
impl From<BatchError> for ApiError {
    fn from(e: BatchError) -> Self {
        let mut p = ApiError::from(e.error).with_root_field();
        p.problem.detail = format!(
            "frame {}: {}; the batch was refused as a whole",
            e.index, p.problem.detail
        );
        p.under(&format!("frames[{}]", e.index)).at_index(e.index)
    }
}

/// A refused reset (nothing changed).
impl From<ResetError> for ApiError {
    fn from(e: ResetError) -> Self {
        match e {
            ResetError::Estimate(e) => e.into(),
            ResetError::Implausible(e) => e.into(),
            ResetError::Unavailable(why) => {
                ApiError::new(ProblemType::StoreUnavailable, why, "").retry_after(1)
            }
        }
    }
}

/// A session that cannot be built from a valid request (paths of the session request).
impl From<SessionError> for ApiError {
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Estimate(e) => e.into(),
            SessionError::Control(e) => e.into(),
            SessionError::Limits(e) => e.into(),
            SessionError::Implausible(e) => e.into(),
        }
    }
}

/// A session that cannot be created.
impl From<CreateError> for ApiError {
    fn from(e: CreateError) -> Self {
        match e {
            CreateError::Full { max } => ApiError::new(
                ProblemType::SessionLimit,
                format!(
                    "the service holds its maximum of {max} sessions; delete one or retry later"
                ),
                "",
            )
            .retry_after(5),
            CreateError::TenantFull { tenant, max } => ApiError::new(
                ProblemType::TenantQuota,
                format!(
                    "tenant `{tenant}` holds its maximum of {max} sessions; delete one or retry later"
                ),
                "",
            )
            .retry_after(30),
            CreateError::Build(e) => e.into(),
        }
    }
}

/// A value outside the session's physical bounds (422 naming the field).
impl From<crate::estimate::limits::Implausible> for ApiError {
    fn from(e: crate::estimate::limits::Implausible) -> Self {
        ApiError::new(
            ProblemType::Implausible,
            format!("{e}; nothing changed"),
            e.field,
        )
    }
}

/// Unusable `limits` of a session request.
impl From<crate::estimate::limits::LimitsError> for ApiError {
    fn from(e: crate::estimate::limits::LimitsError) -> Self {
        ApiError::new(
            ProblemType::InvalidField,
            e.to_string(),
            &format!("limits.{}", e.field),
        )
    }
}

/// A failed store operation: 503, nothing changed, retry. The handler says what it was
/// doing: `.context("reading the store")`.
impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        if let StoreError::NotOwner { .. } = e {
            return ApiError::new(
                ProblemType::SessionMoving,
                format!("{e}: it moved to another replica; nothing changed, retry"),
                "id",
            )
            .retry_after(1);
        }
        ApiError::new(
            ProblemType::StoreUnavailable,
            format!("{e}; nothing changed, retry"),
            "",
        )
        .retry_after(1)
    }
}

/// A session this replica could not take over from another (503: retry, it moves shortly;
/// or 503 `store-unavailable` when the store could not be asked or replayed).
impl From<LeaseError> for ApiError {
    fn from(e: LeaseError) -> Self {
        match e {
            LeaseError::Moving { retry_after, .. } => {
                let secs = retry_after.as_secs_f64().ceil().clamp(1.0, 60.0) as u32;
                ApiError::new(ProblemType::SessionMoving, e.to_string(), "id").retry_after(secs)
            }
            LeaseError::Store(e) => {
                ApiError::from(e).context("taking the session over from another replica")
            }
            LeaseError::Rebuild { .. } => {
                ApiError::new(ProblemType::StoreUnavailable, e.to_string(), "id").retry_after(5)
            }
            LeaseError::Full { .. } => {
                ApiError::new(ProblemType::SessionLimit, e.to_string(), "").retry_after(5)
            }
        }
    }
}

/// A job the queue does not take.
impl From<SubmitError> for ApiError {
    fn from(e: SubmitError) -> Self {
        match e {
            SubmitError::QueueFull { .. } => {
                ApiError::new(ProblemType::JobQueueFull, e.to_string(), "").retry_after(10)
            }
            SubmitError::TenantFull { .. } => {
                ApiError::new(ProblemType::TenantQuota, e.to_string(), "").retry_after(10)
            }
            SubmitError::ShuttingDown => {
                ApiError::new(ProblemType::ShuttingDown, e.to_string(), "").retry_after(1)
            }
            SubmitError::Store(_) => {
                ApiError::new(ProblemType::StoreUnavailable, e.to_string(), "").retry_after(1)
            }
        }
    }
}

/// A malformed CSV of a job submission. The parser does not know which CSV it read: the
/// handler names it, `.context("camera CSV").under("camera_csv")`.
impl From<DataError> for ApiError {
    fn from(e: DataError) -> Self {
        ApiError::new(ProblemType::InvalidDataset, format!("{e}; {NO_JOB}"), "").with_root_field()
    }
}

/// A dataset that does not make a benchmark, about the CSV at fault (`ultrasound_csv`,
/// `camera_csv`; the handler adds `holdout` for the held-out recording), or a setting
/// (`spec.benchmark`).
impl From<BenchmarkError> for ApiError {
    fn from(e: BenchmarkError) -> Self {
        let csv = |source: &str| {
            if source == "camera" {
                "camera_csv"
            } else {
                "ultrasound_csv"
            }
        };
        let field = match &e {
            BenchmarkError::NonFinite { source_name, .. }
            | BenchmarkError::TimeNotIncreasing { source_name, .. } => csv(source_name),
            // A run shorter than the benchmark's transient has an empty scored span.
            BenchmarkError::InsufficientOverlap {
                scored_start,
                scored_end,
                ..
            } if scored_end <= scored_start => {
                return ApiError::new(
                    ProblemType::InvalidDataset,
                    format!(
                        "the run ends at {scored_end:.3} s, before the scored span starts \
                         ({scored_start:.3} s, after spec.benchmark.transient): too few frames; \
                         {NO_JOB}"
                    ),
                    "ultrasound_csv",
                );
            }
            BenchmarkError::InsufficientOverlap { .. } => "camera_csv",
            BenchmarkError::TooFewFrames { .. } => "ultrasound_csv",
            BenchmarkError::Config(s) => {
                return invalid(format!("{e}; {NO_JOB}"), &join_path("spec", s.field));
            }
        };
        ApiError::new(ProblemType::InvalidDataset, format!("{e}; {NO_JOB}"), field)
    }
}

/// A ρ fit that cannot run: its dataset (as [`BenchmarkError`]), or a setting of the job's
/// `spec` (`spec.optimizer.max_evaluations`; `spec` for the estimator or no one setting).
impl From<TuningError> for ApiError {
    fn from(e: TuningError) -> Self {
        match e {
            TuningError::Benchmark(b) => b.into(),
            TuningError::Estimator(_) => invalid(format!("{e}; {NO_JOB}"), "spec"),
            TuningError::Config(ref s) => {
                invalid(format!("{e}; {NO_JOB}"), &join_path("spec", s.field))
            }
            TuningError::Internal(_) => {
                ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
            }
        }
    }
}

/// A simulation setting out of range (422 naming it), a session that cannot be fed (409), or
/// the server's feeds all taken (503, retry in a few seconds).
impl From<SimulationError> for ApiError {
    fn from(e: SimulationError) -> Self {
        match &e {
            SimulationError::Invalid { field, .. } => invalid(e.to_string(), field),
            SimulationError::Conflict(_) => {
                ApiError::new(ProblemType::SimulationConflict, e.to_string(), "id")
            }
            SimulationError::Limit(_) => {
                ApiError::new(ProblemType::SimulationLimit, e.to_string(), "").retry_after(5)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tuning::SettingError;

    /// (status, type, detail, [(field, message)], index).
    fn wire(e: ApiError) -> (u16, String, String, Vec<(String, String)>, Option<usize>) {
        let p = *e.problem;
        let errors = p.errors.into_iter().map(|f| (f.field, f.message)).collect();
        (p.status, p.kind.into_owned(), p.detail, errors, p.index)
    }

    fn one(field: &str, message: &str) -> Vec<(String, String)> {
        vec![(field.to_string(), message.to_string())]
    }

    const INVALID: &str = "urn:microswim:problem:invalid-field";

    #[test]
    fn prefixed_fields_keep_their_messages() {
        let d = "swimmer.mass must be positive (got -1)";
        assert_eq!(
            wire(ApiError::from(ModelError::NotPositive("mass", -1.0)).under_qualified("swimmer")),
            (422, INVALID.into(), d.into(), one("swimmer.mass", d), None)
        );
        let d = "controller.switch.torque_deadband must not be negative (got -1)";
        let e = ControlSetupError::Switch(ModelError::Negative("torque_deadband", -1.0));
        assert_eq!(
            wire(e.into()),
            (
                422,
                INVALID.into(),
                d.into(),
                one("controller.switch.torque_deadband", d),
                None
            )
        );
        let e = ControlError::InfeasibleReference {
            t: f64::NAN,
            g_norm: 0.0,
        };
        let d = e.to_string();
        assert_eq!(
            wire(ControlSetupError::Control(e).into()).3,
            one("controller.reference", &d)
        );
        let e = ApiError::from(ControlError::NonFinite("center.y")).under("controller.reference");
        assert_eq!(e.problem.errors[0].field, "controller.reference.center");
        let e = ControlSetupError::Plant(ControlError::NegativeOrNonFinite("plant.ffr"));
        let d = "plant.ffr (finite, >= 0) must be finite";
        assert_eq!(wire(e.into()).3, one("swimmer", d));
    }

    #[test]
    fn job_and_store_problems_say_what_failed() {
        let d = "held-out camera CSV: missing column `t`; no job was created";
        let e = ApiError::from(DataError::MissingColumn("t"))
            .context("held-out camera CSV")
            .under("holdout.camera_csv");
        assert_eq!(
            wire(e),
            (
                422,
                "urn:microswim:problem:invalid-dataset".into(),
                d.into(),
                one("holdout.camera_csv", d),
                None
            )
        );
        let e = ApiError::from(StoreError::Closed).context("reading the store");
        assert_eq!(e.retry_after, Some(1));
        assert_eq!(
            wire(e),
            (
                503,
                "urn:microswim:problem:store-unavailable".into(),
                "reading the store: the store writer has stopped; nothing changed, retry".into(),
                vec![],
                None
            )
        );
        let e = TuningError::Config(SettingError::new(
            "optimizer.max_evaluations",
            "max_evaluations must be ≥ 10 (got 5)",
        ));
        let d = "invalid setting: max_evaluations must be ≥ 10 (got 5); no job was created";
        assert_eq!(wire(e.into()).3, one("spec.optimizer.max_evaluations", d));
    }

    #[test]
    fn a_batch_names_its_frame() {
        let e = BatchError {
            index: 2,
            error: FrameError::Unavailable("the store failed".into()),
        };
        let m = "the store failed; the frame was not fused, retry it";
        assert_eq!(
            wire(e.into()),
            (
                503,
                "urn:microswim:problem:store-unavailable".into(),
                format!("frame 2: {m}; the batch was refused as a whole"),
                one("frames[2]", m),
                Some(2)
            )
        );
    }
}

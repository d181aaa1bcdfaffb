//! A session the server feeds itself from a virtual swimmer ([`crate::sim::virtual_swimmer`]):
//! `POST /v1/sessions/{id}/simulation` on a new session (no frame yet, no stream attached)
//! starts a task that reads the simulated ultrasound at its frame rate (× `speed`), steps the
//! session with each frame exactly as a stream's frame is stepped (recorded, shown to
//! observers, commands issued), and in closed loop drives the simulated tubes with the
//! amplitudes the session answers. While it runs the session counts as streaming (a client
//! stream gets 409). It ends when the run is over, on `POST …/simulation/stop` or
//! `DELETE …/simulation`, when the session is deleted, expires or moves to another replica, or
//! at shutdown. A restart restores the session's record like any other, but not the feed: the
//! simulation is gone with the process.

use std::sync::{Arc, Mutex, PoisonError};

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;
use utoipa::ToSchema;

use super::{AppliedSpec, FrameInput, Session, StreamGuard};
use crate::control::Reference;
use crate::estimate::AppliedInput;
use crate::metrics::Metrics;
use crate::model::propulsion::TubeAmplitudes;
use crate::sim::scenario::{InputSchedule, PlantMismatch};
use crate::sim::sensors::UltrasoundModel;
use crate::sim::virtual_swimmer::{Applied, Drive, VirtualSwimmer};
use crate::units;

/// Longest simulated run, s (an hour).
pub const MAX_DURATION_SECS: f64 = 3600.0;

/// Largest seed: the largest integer every JSON reader holds exactly.
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// What to simulate (`POST /v1/sessions/{id}/simulation`). Every member is optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SimulationSpec {
    /// Simulated time, s, in (0, 3600] (default 30).
    #[schema(minimum = 0.0, maximum = 3600.0, exclusive_minimum = 0.0)]
    pub duration_secs: f64,
    /// Playback speed in [0.1, 20] (1: real time, one frame every 1/30 s).
    #[schema(minimum = 0.1, maximum = 20.0)]
    pub speed: f64,
    /// Seed of the ultrasound noise and drop-outs (the same seed gives the same frames), in
    /// [0, 2^53 − 1] (exact in every JSON reader).
    #[schema(minimum = 0, maximum = 9_007_199_254_740_991_u64)]
    pub seed: u64,
    /// Steer the simulated swimmer with the session's commands (the session needs a
    /// controller; the swimmer starts on the controller's reference); otherwise the thesis's
    /// open-loop circle inputs drive it.
    pub closed_loop: bool,
    /// Where the simulated swimmer starts (default: the session's `initial`, or the
    /// reference's start in closed loop). Give a heading other than the session's to see the
    /// estimator acquire it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start: Option<SimulatedStart>,
    /// The simulated ultrasound.
    pub ultrasound: SimulatedUltrasound,
    /// How the simulated tank differs from the session's model (1 = exact).
    pub mismatch: SimulatedMismatch,
}

impl Default for SimulationSpec {
    fn default() -> Self {
        SimulationSpec {
            duration_secs: 30.0,
            speed: 1.0,
            seed: 1,
            closed_loop: false,
            start: None,
            ultrasound: SimulatedUltrasound::default(),
            mismatch: SimulatedMismatch::default(),
        }
    }
}

/// The simulated swimmer's start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimulatedStart {
    /// x, m, in [−1, 1].
    #[schema(minimum = -1.0, maximum = 1.0)]
    pub x: f64,
    /// y, m, in [−1, 1].
    #[schema(minimum = -1.0, maximum = 1.0)]
    pub y: f64,
    /// Heading, rad, in [−6.3, 6.3] (a turn either way).
    #[serde(default)]
    #[schema(minimum = -6.3, maximum = 6.3)]
    pub phi: f64,
}

/// The simulated ultrasound tracker (30 frames/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SimulatedUltrasound {
    /// Position noise σ per axis, m, in [0, 1e-3] (default 5e-5).
    #[schema(minimum = 0.0, maximum = 0.001)]
    pub sigma: f64,
    /// Probability that an axis drops a frame, in [0, 0.9] (default 0).
    #[schema(minimum = 0.0, maximum = 0.9)]
    pub dropout: f64,
    /// Probability that an axis reports a speckle jump of 10 σ, in [0, 0.5] (default 0).
    #[schema(minimum = 0.0, maximum = 0.5)]
    pub outlier_prob: f64,
}

impl Default for SimulatedUltrasound {
    fn default() -> Self {
        let m = UltrasoundModel::default();
        SimulatedUltrasound {
            sigma: m.sigma,
            dropout: m.dropout,
            outlier_prob: m.outlier_prob,
        }
    }
}

/// The simulated tank against the model: each a factor in [0.5, 2] (default 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SimulatedMismatch {
    /// Real thrust over the thrust the frames report.
    #[schema(minimum = 0.5, maximum = 2.0)]
    pub thrust: f64,
    /// Real torque over the torque the frames report.
    #[schema(minimum = 0.5, maximum = 2.0)]
    pub torque: f64,
    /// Real translational drag over the model's.
    #[schema(minimum = 0.5, maximum = 2.0)]
    pub drag: f64,
    /// Real friction over the model's.
    #[schema(minimum = 0.5, maximum = 2.0)]
    pub friction: f64,
}

impl Default for SimulatedMismatch {
    fn default() -> Self {
        SimulatedMismatch {
            thrust: 1.0,
            torque: 1.0,
            drag: 1.0,
            friction: 1.0,
        }
    }
}

/// Why a simulation cannot start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimulationError {
    /// A setting is out of range; `field` is its path in the request.
    #[error("{field}: {message}")]
    Invalid {
        /// Path of the setting (`mismatch.thrust`).
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The session cannot be fed: it has frames, a stream or a simulation already.
    #[error("{0}")]
    Conflict(&'static str),
    /// `max_simulations` feeds are running.
    #[error("{0} simulations are running (max_simulations); try again when one ends")]
    Limit(usize),
}

impl SimulationSpec {
    /// Checks every range (the first offending field is named).
    pub fn validate(&self) -> Result<(), SimulationError> {
        let check = |ok: bool, field: &'static str, range: &str, v: f64| {
            if ok && v.is_finite() {
                Ok(())
            } else {
                Err(SimulationError::Invalid {
                    field,
                    message: format!("must be {range} (got {v})"),
                })
            }
        };
        let d = self.duration_secs;
        check(
            d > 0.0 && d <= MAX_DURATION_SECS,
            "duration_secs",
            "in (0, 3600]",
            d,
        )?;
        let s = self.speed;
        check((0.1..=20.0).contains(&s), "speed", "in [0.1, 20]", s)?;
        if self.seed > MAX_SEED {
            return Err(SimulationError::Invalid {
                field: "seed",
                message: format!("must be at most 2^53 - 1 (got {})", self.seed),
            });
        }
        if let Some(st) = &self.start {
            check(
                st.x.abs() <= 1.0,
                "start.x",
                "a finite position within 1 m",
                st.x,
            )?;
            check(
                st.y.abs() <= 1.0,
                "start.y",
                "a finite position within 1 m",
                st.y,
            )?;
            check(
                st.phi.abs() <= 6.3,
                "start.phi",
                "in [-6.3, 6.3] rad",
                st.phi,
            )?;
        }
        let u = &self.ultrasound;
        check(
            (0.0..=1e-3).contains(&u.sigma),
            "ultrasound.sigma",
            "in [0, 1e-3] m",
            u.sigma,
        )?;
        check(
            (0.0..=0.9).contains(&u.dropout),
            "ultrasound.dropout",
            "in [0, 0.9]",
            u.dropout,
        )?;
        check(
            (0.0..=0.5).contains(&u.outlier_prob),
            "ultrasound.outlier_prob",
            "in [0, 0.5]",
            u.outlier_prob,
        )?;
        let m = &self.mismatch;
        for (field, v) in [
            ("mismatch.thrust", m.thrust),
            ("mismatch.torque", m.torque),
            ("mismatch.drag", m.drag),
            ("mismatch.friction", m.friction),
        ] {
            check((0.5..=2.0).contains(&v), field, "in [0.5, 2]", v)?;
        }
        Ok(())
    }
}

/// Where a simulation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SimulationState {
    /// Feeding frames.
    Running,
    /// Every frame of the run was fed.
    Finished,
    /// Ended early: `…/simulation/stop` or `DELETE`, the session deleted, expired or moved, or shutdown.
    Stopped,
    /// A frame's record could not be written (the session is being rebuilt).
    Failed,
}

/// A simulation's progress and how well the session tracks the simulated truth
/// (`GET /v1/sessions/{id}/simulation`).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SimulationStatus {
    /// Where it is.
    pub state: SimulationState,
    /// Why it ended, when it ended early or failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// Frames in the whole run.
    pub frames_total: u64,
    /// Frames the session accepted.
    pub frames_fed: u64,
    /// Frames the session refused (each refusal is also in its metrics).
    pub frames_refused: u64,
    /// Simulated time of the last frame fed, s.
    pub t: f64,
    /// The simulated swimmer at the last frame: x, y (m) and heading (rad).
    pub truth: Option<[f64; 3]>,
    /// RMS distance of the session's estimate from the truth over the frames fed, m.
    pub position_rmse: Option<f64>,
    /// RMS distance of the raw ultrasound fixes (frames with both axes) from the truth, m.
    pub raw_rmse: Option<f64>,
    /// The estimate's heading error at the last frame, rad in (−π, π].
    pub heading_error: Option<f64>,
    /// Closed loop: RMS distance of the simulated swimmer from the controller's reference over
    /// the frames fed, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking_rmse: Option<f64>,
    /// What was asked.
    pub spec: SimulationSpec,
}

/// A running or ended simulation of one session.
#[derive(Debug)]
pub struct Simulation {
    status: Mutex<SimulationStatus>,
    stop: CancellationToken,
    /// Deleted (`DELETE …/simulation`): stopped and no longer shown; the session still
    /// counts as simulated (at most one feed, ever).
    deleted: std::sync::atomic::AtomicBool,
}

impl Simulation {
    /// Its status now.
    pub fn status(&self) -> SimulationStatus {
        self.status
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    /// Asks the feed to stop (it ends before its next frame).
    pub fn stop(&self) {
        self.stop.cancel();
    }

    /// Stops the feed and forgets it: [`Simulation::is_deleted`] from now on.
    pub fn delete(&self) {
        self.deleted
            .store(true, std::sync::atomic::Ordering::Release);
        self.stop();
    }

    /// Whether it was deleted.
    pub fn is_deleted(&self) -> bool {
        self.deleted.load(std::sync::atomic::Ordering::Acquire)
    }

    fn update(&self, f: impl FnOnce(&mut SimulationStatus)) {
        f(&mut self.status.lock().unwrap_or_else(PoisonError::into_inner));
    }
}

/// The feeds running on one server, against `max_simulations`.
#[derive(Debug, Clone, Default)]
pub struct SimulationSlots(Arc<std::sync::atomic::AtomicUsize>);

/// One running feed's slot (given back when the feed ends).
#[derive(Debug)]
struct Slot {
    slots: SimulationSlots,
    gauge: prometheus::IntGauge,
}

impl SimulationSlots {
    fn take(&self, max: usize, gauge: &prometheus::IntGauge) -> Option<Slot> {
        use std::sync::atomic::Ordering;
        self.0
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()?;
        gauge.inc();
        Some(Slot {
            slots: self.clone(),
            gauge: gauge.clone(),
        })
    }

    /// Feeds running now.
    pub fn running(&self) -> usize {
        self.0.load(std::sync::atomic::Ordering::Acquire)
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.slots
            .0
            .fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
        self.gauge.dec();
    }
}

/// The virtual swimmer `spec` asks for, for `session`.
fn swimmer(
    session: &Session,
    spec: &SimulationSpec,
) -> Result<(VirtualSwimmer, Option<Reference>), SimulationError> {
    let s = session.spec();
    let (start, drive, reference) = if spec.closed_loop {
        let c = s.controller.as_ref().ok_or(SimulationError::Invalid {
            field: "closed_loop",
            message: "closed loop needs a session with a controller".into(),
        })?;
        let start = match spec.start {
            Some(st) => [st.x, st.y, st.phi],
            None => reference_start(&c.reference, session)?,
        };
        (start, Drive::ClosedLoop, Some(c.reference))
    } else {
        let start = match spec.start {
            Some(st) => [st.x, st.y, st.phi],
            None => [s.initial.x, s.initial.y, s.initial.phi],
        };
        (
            start,
            Drive::OpenLoop(InputSchedule::circle(&s.params)),
            None,
        )
    };
    let ultrasound = UltrasoundModel {
        sigma: spec.ultrasound.sigma,
        dropout: spec.ultrasound.dropout,
        outlier_prob: spec.ultrasound.outlier_prob,
        ..UltrasoundModel::default()
    };
    let m = spec.mismatch;
    let swimmer = VirtualSwimmer::new(
        s.params,
        start,
        drive,
        ultrasound,
        PlantMismatch {
            thrust: m.thrust,
            torque: m.torque,
            drag: m.drag,
            friction: m.friction,
        },
        spec.seed,
        spec.duration_secs,
    );
    Ok((swimmer, reference))
}

/// The pose the reference starts from (m, m, rad).
fn reference_start(reference: &Reference, session: &Session) -> Result<[f64; 3], SimulationError> {
    let plant = session.spec().params.to_plant();
    let r = reference
        .signals(&plant, 0.0)
        .map_err(|e| SimulationError::Invalid {
            field: "closed_loop",
            message: format!("the controller's reference has no start pose ({e})"),
        })?;
    Ok([r.p[0] / units::LENGTH, r.p[1] / units::LENGTH, r.phi])
}

/// Starts feeding `session` from the virtual swimmer of `spec` (validated here). The session
/// must be new: no frame, no stream, never simulated.
pub fn start(
    session: &Arc<Session>,
    spec: SimulationSpec,
    server: &FeedContext,
) -> Result<Arc<Simulation>, SimulationError> {
    spec.validate()?;
    let (swimmer, reference) = swimmer(session, &spec)?;
    if session.snapshot().frames > 0 {
        return Err(SimulationError::Conflict(
            "the session has frames already: a simulation feeds a new session",
        ));
    }
    if session.simulation().is_some() {
        return Err(SimulationError::Conflict(
            "the session has been simulated already",
        ));
    }
    let slot = server
        .slots
        .take(server.max, &server.metrics.simulations)
        .ok_or(SimulationError::Limit(server.max))?;
    let guard = session.attach_stream().ok_or(SimulationError::Conflict(
        "the session has a stream attached; close it first",
    ))?;
    let sim = Arc::new(Simulation {
        status: Mutex::new(SimulationStatus {
            state: SimulationState::Running,
            detail: None,
            frames_total: swimmer.frames(),
            frames_fed: 0,
            frames_refused: 0,
            t: 0.0,
            truth: None,
            position_rmse: None,
            raw_rmse: None,
            heading_error: None,
            tracking_rmse: None,
            spec,
        }),
        stop: CancellationToken::new(),
        deleted: Default::default(),
    });
    let sim_task = Arc::clone(&sim);
    if session.simulation.set(Arc::clone(&sim)).is_err() {
        return Err(SimulationError::Conflict(
            "the session has been simulated already",
        ));
    }
    let (metrics, shutdown) = (server.metrics.clone(), server.shutdown.clone());
    let tank = Tank { swimmer, reference };
    server.tracker.spawn(async move {
        feed(guard, tank, Arc::clone(&sim_task), metrics, shutdown).await;
        drop(slot);
    });
    Ok(sim)
}

/// What a feed needs of the server.
#[derive(Debug)]
pub struct FeedContext<'a> {
    /// The running feeds.
    pub slots: &'a SimulationSlots,
    /// `max_simulations`.
    pub max: usize,
    /// The server's metrics.
    pub metrics: &'a Metrics,
    /// Cancelled at shutdown.
    pub shutdown: &'a CancellationToken,
    /// Where the feed task is tracked (shutdown waits for it).
    pub tracker: &'a tokio_util::task::TaskTracker,
}

/// Running sums of the errors against the truth.
#[derive(Debug, Default)]
struct Score {
    sq_est: f64,
    n_est: u64,
    sq_raw: f64,
    n_raw: u64,
    sq_track: f64,
}

/// The simulated tank and, in closed loop, the path its swimmer should follow.
struct Tank {
    swimmer: VirtualSwimmer,
    reference: Option<Reference>,
}

/// The feed: one frame per period until the run ends or something stops it.
async fn feed(
    guard: StreamGuard,
    tank: Tank,
    sim: Arc<Simulation>,
    metrics: Metrics,
    shutdown: CancellationToken,
) {
    let session = Arc::clone(guard.session());
    let Tank {
        mut swimmer,
        reference,
    } = tank;
    let plant = session.spec().params.to_plant();
    let speed = sim.status().spec.speed;
    let period = std::time::Duration::from_secs_f64(swimmer.period() / speed);
    let mut tick = tokio::time::interval(period);
    // A late tick (a paused machine) is not made up in a burst: the simulated clock waits.
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut score = Score::default();
    let ended = loop {
        tokio::select! {
            _ = tick.tick() => {}
            () = sim.stop.cancelled() => break Some("stopped by request"),
            () = session.closed().cancelled() => break Some(if session.is_fenced() {
                "the session moved to another replica"
            } else {
                "the session was deleted or expired"
            }),
            () = shutdown.cancelled() => break Some("the server is shutting down"),
        }
        let Some(f) = swimmer.read() else {
            break None;
        };
        let frame = FrameInput {
            t: f.t,
            z: f.z,
            applied: Some(match f.applied {
                Applied::Force(u) => AppliedSpec::Force(AppliedInput {
                    force: u.force,
                    torque: u.torque,
                }),
                Applied::Amplitudes(a) => AppliedSpec::Amplitudes(a),
            }),
        };
        let command: Option<TubeAmplitudes> = match session.step(&frame, &metrics) {
            Ok((out, pending)) => {
                if let Err(e) = pending.committed(&session).await {
                    sim.update(|s| {
                        s.state = SimulationState::Failed;
                        s.detail = Some(e.to_string());
                    });
                    return;
                }
                let e = &out.estimate.state;
                let (dx, dy) = (e[0] - f.truth[0], e[2] - f.truth[1]);
                score.sq_est += dx * dx + dy * dy;
                score.n_est += 1;
                if let (Some(x), Some(y)) = (f.z.x, f.z.y) {
                    let (rx, ry) = (x - f.truth[0], y - f.truth[1]);
                    score.sq_raw += rx * rx + ry * ry;
                    score.n_raw += 1;
                }
                let dphi = (e[4] - f.truth[2] + std::f64::consts::PI)
                    .rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                let tracking = reference.as_ref().and_then(|r| {
                    let p = r.signals(&plant, f.t).ok()?.p;
                    let (ex, ey) = (
                        f.truth[0] - p[0] / units::LENGTH,
                        f.truth[1] - p[1] / units::LENGTH,
                    );
                    score.sq_track += ex * ex + ey * ey;
                    Some((score.sq_track / score.n_est as f64).sqrt())
                });
                sim.update(|s| {
                    s.frames_fed += 1;
                    s.t = f.t;
                    s.truth = Some(f.truth);
                    s.position_rmse = Some((score.sq_est / score.n_est as f64).sqrt());
                    s.raw_rmse =
                        (score.n_raw > 0).then(|| (score.sq_raw / score.n_raw as f64).sqrt());
                    s.heading_error = Some(dphi);
                    s.tracking_rmse = tracking;
                });
                Some(out.command.amplitudes)
            }
            Err(_) => {
                sim.update(|s| {
                    s.frames_refused += 1;
                    s.t = f.t;
                });
                // Refused: the tubes keep the command in force (all off without one).
                Some(session.current_command().amplitudes)
            }
        };
        swimmer.advance(command);
    };
    sim.update(|s| match ended {
        None => s.state = SimulationState::Finished,
        Some(why) => {
            s.state = SimulationState::Stopped;
            s.detail = Some(why.into());
        }
    });
    drop(guard);
}

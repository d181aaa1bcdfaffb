//! A simulated tank advanced one frame at a time, for a session fed by the server itself
//! (`POST /v1/sessions/{id}/simulation`): the plant of `params` (off by a [`PlantMismatch`], as
//! a real tank is), the ultrasound tracker, and either open-loop inputs or, in closed loop, the
//! amplitudes the session's controller answers. [`super::scenario::OpenLoop::run`] computes a
//! whole run at once; this is the same plant and sensor stepped frame by frame, because in
//! closed loop each frame's input is only known once the previous frame has been answered.

use crate::estimate::{AppliedInput, Measurement};
use crate::model::integrate::propagate;
use crate::model::propulsion::{InputSwitch, TubeAmplitudes};
use crate::model::{GeneralizedForce, Plant, State, SwimmerParams};
use crate::units;

use super::SIM_SUBSTEP;
use super::scenario::{InputSchedule, PlantMismatch};
use super::sensors::{UltrasoundModel, UltrasoundTracker};

/// Where a virtual swimmer's inputs come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Drive {
    /// A schedule of generalised forces (nominal: the plant gets them through the mismatch).
    OpenLoop(InputSchedule),
    /// The amplitudes of the session's answers, through the swimmer's tubes.
    ClosedLoop,
}

/// The input a frame reports as applied over the period before it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Applied {
    /// A nominal generalised force (SI).
    Force(AppliedInput),
    /// Tube amplitudes (m).
    Amplitudes(TubeAmplitudes),
}

/// One frame of the simulated ultrasound, with the truth it was read from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimulatedFrame {
    /// Time, s (0 at the first frame).
    pub t: f64,
    /// The readings (a dropped axis is `None`).
    pub z: Measurement,
    /// What the lab believes was applied since the previous frame.
    pub applied: Applied,
    /// True position (m) and heading (rad) at `t`.
    pub truth: [f64; 3],
}

/// The tank, between frames.
#[derive(Debug, Clone)]
pub struct VirtualSwimmer {
    params: SwimmerParams,
    /// The plant as it really is (drag and friction scaled by the mismatch).
    plant: Plant,
    mismatch: PlantMismatch,
    drive: Drive,
    tracker: UltrasoundTracker,
    dt: f64,
    q: State,
    /// Index of the next frame.
    k: u64,
    /// Frames in the run (k = 0 ..= last).
    last: u64,
    /// What was applied over the period ending at the next frame.
    applied: Applied,
}

impl VirtualSwimmer {
    /// A swimmer at rest at `start` (x, y in m, heading in rad) for `duration` s, read by
    /// `ultrasound` (its `rate` is the frame rate) with the random stream of `seed`.
    pub fn new(
        params: SwimmerParams,
        start: [f64; 3],
        drive: Drive,
        ultrasound: UltrasoundModel,
        mismatch: PlantMismatch,
        seed: u64,
        duration: f64,
    ) -> Self {
        let mut plant = params.to_plant();
        plant.xv1 *= mismatch.drag;
        plant.yv2 *= mismatch.drag;
        plant.ffr = plant.ffr.map(|f| f * mismatch.friction);
        let applied = match &drive {
            Drive::OpenLoop(s) => {
                let (force, torque) = s.at(0.0);
                Applied::Force(AppliedInput { force, torque })
            }
            Drive::ClosedLoop => Applied::Amplitudes(TubeAmplitudes::default()),
        };
        VirtualSwimmer {
            params,
            plant,
            mismatch,
            drive,
            tracker: UltrasoundTracker::new(ultrasound, seed),
            dt: 1.0 / ultrasound.rate,
            q: State::new(
                start[0] * units::LENGTH,
                0.0,
                start[1] * units::LENGTH,
                0.0,
                start[2],
                0.0,
            ),
            k: 0,
            last: (duration * ultrasound.rate).round() as u64,
            applied,
        }
    }

    /// Frames in the whole run.
    pub fn frames(&self) -> u64 {
        self.last + 1
    }

    /// The frame period, s.
    pub fn period(&self) -> f64 {
        self.dt
    }

    /// Reads the next frame (`None` once the run is over). Call [`VirtualSwimmer::advance`]
    /// after each, with the answer's amplitudes in closed loop.
    pub fn read(&mut self) -> Option<SimulatedFrame> {
        if self.k > self.last {
            return None;
        }
        let t = self.k as f64 * self.dt;
        let si = units::state_to_si(&self.q);
        let r = self.tracker.read(t, [si[0], si[2]]);
        Some(SimulatedFrame {
            t,
            z: Measurement {
                x: r.pos[0],
                y: r.pos[1],
                vx: r.vel[0],
                vy: r.vel[1],
            },
            applied: self.applied,
            truth: [si[0], si[2], si[4]],
        })
    }

    /// Moves the plant to the next frame. Closed loop: `command` drives the tubes (all off
    /// when `None`: no answer, or an answer without a command); open loop: the schedule does
    /// and `command` is ignored.
    pub fn advance(&mut self, command: Option<TubeAmplitudes>) {
        let t = self.k as f64 * self.dt;
        let (u, applied) = match &self.drive {
            Drive::OpenLoop(s) => {
                let (force, torque) = s.at(t);
                (
                    GeneralizedForce::from_si(
                        force * self.mismatch.thrust,
                        torque * self.mismatch.torque,
                    ),
                    Applied::Force(AppliedInput { force, torque }),
                )
            }
            Drive::ClosedLoop => {
                let amps = command.unwrap_or_default();
                let mut u = InputSwitch::forward(&self.params.tubes, &amps);
                u.force *= self.mismatch.thrust;
                u.torque *= self.mismatch.torque;
                (u, Applied::Amplitudes(amps))
            }
        };
        self.q = propagate(&self.plant, &self.q, u, self.dt, SIM_SUBSTEP);
        self.applied = applied;
        self.k += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario::OpenLoop;

    /// Frame by frame, open loop, it is the same run as the batch simulator's (same plant,
    /// same sensor stream), so what the server feeds is what `microswim simulate` writes.
    #[test]
    fn open_loop_frame_by_frame_reproduces_the_batch_simulation() {
        let mut batch = OpenLoop::circle(SwimmerParams::default_preset(), 9);
        batch.duration = 3.0;
        batch.mismatch = PlantMismatch {
            thrust: 0.93,
            torque: 1.08,
            drag: 1.1,
            friction: 0.9,
        };
        batch.ultrasound.dropout = 0.1;
        // One camera sample per frame: the batch run then integrates over whole periods.
        batch.camera.rate = batch.ultrasound.rate;
        let (run, _) = batch.run();
        let mut live = VirtualSwimmer::new(
            batch.params,
            batch.start,
            Drive::OpenLoop(batch.inputs.clone()),
            batch.ultrasound,
            batch.mismatch,
            batch.seed,
            batch.duration,
        );
        assert_eq!(live.frames(), run.frames.len() as u64);
        for f in &run.frames {
            let s = live.read().expect("a frame per batch frame");
            assert_eq!(s.t, f.t);
            assert_eq!((s.z.x, s.z.y), (f.x, f.y));
            let truth = f.truth.unwrap();
            for (a, b) in s.truth.iter().zip([truth.x, truth.y, truth.phi]) {
                assert!((a - b).abs() <= 1e-12 * b.abs().max(1e-3), "{a} vs {b}");
            }
            let Applied::Force(u) = s.applied else {
                panic!("open loop reports forces")
            };
            assert_eq!((u.force, u.torque), (f.force, f.torque));
            live.advance(None);
        }
        assert!(live.read().is_none());
    }

    /// Closed loop: the plant moves only as commanded (at rest with all tubes off, forward
    /// with the forward tube), and the frame reports the amplitudes that drove it.
    #[test]
    fn closed_loop_moves_as_commanded_and_reports_the_amplitudes() {
        let params = SwimmerParams::default_preset();
        let quiet = UltrasoundModel {
            sigma: 0.0,
            ..UltrasoundModel::default()
        };
        let new = || {
            VirtualSwimmer::new(
                params,
                [1e-3, 2e-3, 0.0],
                Drive::ClosedLoop,
                quiet,
                PlantMismatch::NONE,
                1,
                2.0,
            )
        };
        let (mut idle, mut pushed) = (new(), new());
        let fwd = TubeAmplitudes {
            fwd: 3e-6,
            ccw: 0.0,
            cw: 0.0,
        };
        for _ in 0..30 {
            idle.read();
            idle.advance(None);
            pushed.read();
            pushed.advance(Some(fwd));
        }
        let (a, b) = (idle.read().unwrap(), pushed.read().unwrap());
        assert_eq!(a.truth, [1e-3, 2e-3, 0.0]);
        assert!(
            b.truth[0] > 1e-3 + 1e-5,
            "pushed forward along +x: {:?}",
            b.truth
        );
        assert!((b.truth[1] - 2e-3).abs() < 1e-9 && b.truth[2].abs() < 1e-9);
        assert_eq!(b.applied, Applied::Amplitudes(fwd));
        assert_eq!(b.z.x, Some(b.truth[0]));
    }
}

//! Open-loop scenarios: the thesis's circle experiment and user-given input schedules.
//! Produces recordings in the `shared/data` format (ultrasound + camera), with truth.

use serde::{Deserialize, Serialize};

use super::SIM_SUBSTEP;
use super::sensors::{CameraModel, UltrasoundModel, UltrasoundTracker};
use crate::data::{CameraSample, NoiseHeader, RunHeader, Truth, UltrasoundFrame, UltrasoundRun};
use crate::model::{GeneralizedForce, State, SwimmerParams, integrate::propagate};
use crate::sim::rng::Rng;
use crate::units;

/// A piecewise-constant input: from time `t` on, apply (force, torque) (SI).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InputSegment {
    /// Start time, s.
    pub t: f64,
    /// Thrust, N.
    pub force: f64,
    /// Torque, N·m.
    pub torque: f64,
}

/// An input schedule (segments sorted by start time).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputSchedule {
    /// Segments; before the first one the input is zero.
    pub segments: Vec<InputSegment>,
}

impl InputSchedule {
    /// Constant input from t = 0.
    pub fn constant(force: f64, torque: f64) -> Self {
        InputSchedule {
            segments: vec![InputSegment {
                t: 0.0,
                force,
                torque,
            }],
        }
    }

    /// The circle of model.md §7.6 for a parameter set: steady surge 0.5 mm/s and yaw rate
    /// 0.25 rad/s (R = 2 mm), thrust and torque computed from the plant (friction included).
    pub fn circle(params: &SwimmerParams) -> Self {
        let v1 = 0.5e-3;
        let w = 0.25;
        let force = params.xv1 * v1 + params.friction[0] * (v1 / params.friction_eps[0]).tanh();
        let torque = params.nv3 * w + params.friction[2] * (w / params.friction_eps[1]).tanh();
        Self::constant(force, torque)
    }

    /// Parses `t,force,torque` lines (a header line is allowed).
    pub fn parse_csv(text: &str) -> Result<Self, String> {
        let mut segments = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') || line.starts_with('t') {
                continue;
            }
            let v: Vec<f64> = line
                .split(',')
                .map(|s| s.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|e| format!("line {}: {e}", i + 1))?;
            if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
                return Err(format!("line {}: expected finite `t,force,torque`", i + 1));
            }
            if segments.last().is_some_and(|s: &InputSegment| s.t >= v[0]) {
                return Err(format!("line {}: times must increase", i + 1));
            }
            segments.push(InputSegment {
                t: v[0],
                force: v[1],
                torque: v[2],
            });
        }
        if segments.is_empty() {
            return Err("no input segments".into());
        }
        Ok(InputSchedule { segments })
    }

    /// The input active at time `t` (SI).
    pub fn at(&self, t: f64) -> (f64, f64) {
        self.segments
            .iter()
            .rev()
            .find(|s| s.t <= t + 1e-12)
            .map_or((0.0, 0.0), |s| (s.force, s.torque))
    }
}

/// How the simulated tank differs from the model the recording reports (a real tank never
/// matches it): the plant's thrust is `thrust × F`, its torque `torque × τ`, its translational
/// drag `drag × (Xv1, Yv2)` and its friction `friction × Ffr`, while the recording's header
/// and its `F`, `tau` columns keep the nominal values. All 1 = an exact model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlantMismatch {
    /// Thrust gain.
    pub thrust: f64,
    /// Torque gain.
    pub torque: f64,
    /// Translational drag scale.
    pub drag: f64,
    /// Friction scale.
    pub friction: f64,
}

impl PlantMismatch {
    /// The exact model.
    pub const NONE: PlantMismatch = PlantMismatch {
        thrust: 1.0,
        torque: 1.0,
        drag: 1.0,
        friction: 1.0,
    };
}

impl Default for PlantMismatch {
    fn default() -> Self {
        Self::NONE
    }
}

/// Issue 14's Monte Carlo draws: `runs` open-loop runs of 20 s for `params`, the plant's thrust
/// and torque gains in ±20 %, drag and friction scales in ±30 %, the start heading anywhere in
/// ±π, 5 % drop-outs; even runs are circles, odd runs turn left and then right (the turn
/// reverses at 10 s). The same `seed` gives the same runs (the test uses 14).
pub fn mismatch_monte_carlo(params: &SwimmerParams, seed: u64, runs: usize) -> Vec<OpenLoop> {
    let circle = InputSchedule::circle(params);
    let (f0, t0) = circle.at(0.0);
    let mut rng = Rng::new(seed);
    (0..runs)
        .map(|i| {
            let mut sim = OpenLoop::circle(*params, rng.next_u64());
            sim.duration = 20.0;
            sim.start[2] = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
            sim.ultrasound.dropout = 0.05;
            sim.mismatch = PlantMismatch {
                thrust: rng.uniform(0.8, 1.2),
                torque: rng.uniform(0.8, 1.2),
                drag: rng.uniform(0.7, 1.3),
                friction: rng.uniform(0.7, 1.3),
            };
            if i % 2 == 1 {
                sim.inputs = InputSchedule {
                    segments: vec![
                        InputSegment {
                            t: 0.0,
                            force: f0,
                            torque: t0,
                        },
                        InputSegment {
                            t: 10.0,
                            force: f0,
                            torque: -t0,
                        },
                    ],
                };
            }
            sim
        })
        .collect()
}

/// Everything an open-loop simulation needs.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenLoop {
    /// Plant parameters.
    pub params: SwimmerParams,
    /// Initial position (m) and heading (rad).
    pub start: [f64; 3],
    /// Initial velocity (m/s) and yaw rate (rad/s), [ẋ, ẏ, φ̇]; the experiments start at rest.
    pub start_velocity: [f64; 3],
    /// Inputs.
    pub inputs: InputSchedule,
    /// Duration, s.
    pub duration: f64,
    /// Ultrasound tracker.
    pub ultrasound: UltrasoundModel,
    /// Camera benchmark.
    pub camera: CameraModel,
    /// Seed of every random draw.
    pub seed: u64,
    /// How the plant differs from `params` and the reported inputs.
    pub mismatch: PlantMismatch,
}

impl OpenLoop {
    /// The thesis's circle experiment (model.md §7.6) for `params`, 30 s.
    pub fn circle(params: SwimmerParams, seed: u64) -> Self {
        OpenLoop {
            params,
            start: [3.645e-3, 1.645e-3, 0.0],
            start_velocity: [0.0; 3],
            inputs: InputSchedule::circle(&params),
            duration: 30.0,
            ultrasound: UltrasoundModel::default(),
            camera: CameraModel::default(),
            seed,
            mismatch: PlantMismatch::NONE,
        }
    }

    /// Runs the plant and both sensors. Inputs are sampled at ultrasound frames (ZOH).
    pub fn run(&self) -> (UltrasoundRun, Vec<CameraSample>) {
        let mm = self.mismatch;
        let mut p = self.params.to_plant();
        p.xv1 *= mm.drag;
        p.yv2 *= mm.drag;
        p.ffr = p.ffr.map(|f| f * mm.friction);
        let dt = 1.0 / self.ultrasound.rate;
        let n = (self.duration * self.ultrasound.rate).round() as usize;
        let cam_per_frame = (self.camera.rate / self.ultrasound.rate).round().max(1.0) as usize;
        let mut tracker = UltrasoundTracker::new(self.ultrasound, self.seed);
        let mut cam_rng = Rng::new(self.seed ^ 0xCA3E_7A11);
        let [vx, vy, omega] = self.start_velocity;
        let mut q = units::state_from_si(&State::new(
            self.start[0],
            vx,
            self.start[1],
            vy,
            self.start[2],
            omega,
        ));
        let mut frames = Vec::with_capacity(n + 1);
        let mut camera = Vec::with_capacity(n * cam_per_frame + 1);
        for k in 0..=n {
            let t = k as f64 * dt;
            let si = units::state_to_si(&q);
            let reading = tracker.read(t, [si[0], si[2]]);
            let (force, torque) = self.inputs.at(t);
            frames.push(UltrasoundFrame {
                t,
                x: reading.pos[0],
                y: reading.pos[1],
                vx: reading.vel[0],
                vy: reading.vel[1],
                force,
                torque,
                truth: Some(Truth {
                    x: si[0],
                    y: si[2],
                    phi: si[4],
                    vx: si[1],
                    vy: si[3],
                    omega: si[5],
                }),
            });
            if k == n {
                camera.push(self.camera_sample(t, &si, &mut cam_rng));
                break;
            }
            let u = GeneralizedForce::from_si(force * mm.thrust, torque * mm.torque);
            let h = dt / cam_per_frame as f64;
            for j in 0..cam_per_frame {
                let sj = units::state_to_si(&q);
                camera.push(self.camera_sample(t + j as f64 * h, &sj, &mut cam_rng));
                q = propagate(&p, &q, u, h, SIM_SUBSTEP);
            }
        }
        let header = RunHeader {
            scenario: "microswim-sim".into(),
            m: self.params.mass,
            i0: self.params.inertia,
            xv1: self.params.xv1,
            yv2: self.params.yv2,
            nv3: self.params.nv3,
            friction: self.params.friction,
            friction_eps: self.params.friction_eps,
            noise: NoiseHeader {
                sigma: Some(self.ultrasound.sigma),
            },
        };
        (UltrasoundRun { header, frames }, camera)
    }

    fn camera_sample(&self, t: f64, si: &State, rng: &mut Rng) -> CameraSample {
        CameraSample {
            t,
            x: si[0] + rng.normal() * self.camera.sigma,
            y: si[2] + rng.normal() * self.camera.sigma,
            phi: si[4],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_has_the_designed_radius_and_is_deterministic() {
        let sim = OpenLoop::circle(SwimmerParams::default_preset(), 3);
        let (run, cam) = sim.run();
        assert_eq!(run.frames.len(), 901);
        assert_eq!(cam.len(), 1801);
        // Steady state: speed 0.5 mm/s, yaw rate 0.25 rad/s → R = 2 mm.
        let last = run.frames.last().unwrap().truth.unwrap();
        let speed = (last.vx * last.vx + last.vy * last.vy).sqrt();
        assert!((speed - 0.5e-3).abs() < 0.02e-3, "speed {speed}");
        assert!((last.omega - 0.25).abs() < 0.01, "omega {}", last.omega);
        let (again, _) = sim.run();
        assert_eq!(run, again);
        let noise: f64 = run
            .frames
            .iter()
            .map(|f| (f.x.unwrap() - f.truth.unwrap().x).powi(2))
            .sum::<f64>()
            / run.frames.len() as f64;
        assert!(
            (noise.sqrt() - 5e-5).abs() < 0.5e-5,
            "noise σ {}",
            noise.sqrt()
        );
    }

    #[test]
    fn schedule_parsing_and_lookup() {
        let s = InputSchedule::parse_csv("t,force,torque\n0,1e-9,0\n2.5,2e-9,1e-13\n").unwrap();
        assert_eq!(s.at(1.0), (1e-9, 0.0));
        assert_eq!(s.at(3.0), (2e-9, 1e-13));
        assert!(InputSchedule::parse_csv("0,1,2\n0,1,2\n").is_err());
        assert!(InputSchedule::parse_csv("0,NaN,2\n").is_err());
    }

    #[test]
    fn dropouts_and_outliers_appear_at_the_configured_rates() {
        let mut sim = OpenLoop::circle(SwimmerParams::default_preset(), 9);
        sim.ultrasound.dropout = 0.15;
        sim.ultrasound.outlier_prob = 0.02;
        let (run, _) = sim.run();
        let dropped =
            run.frames.iter().filter(|f| f.x.is_none()).count() as f64 / run.frames.len() as f64;
        assert!((dropped - 0.15).abs() < 0.04, "dropout rate {dropped}");
        let big = run
            .frames
            .iter()
            .filter_map(|f| f.x.map(|x| (x - f.truth.unwrap().x).abs()))
            .filter(|e| *e > 6.0 * 5e-5)
            .count() as f64
            / run.frames.len() as f64;
        assert!(big > 0.005 && big < 0.04, "outlier rate {big}");
    }
}

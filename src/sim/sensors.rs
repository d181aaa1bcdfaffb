//! Sensor models: ultrasound (one transducer per axis, 30 FPS) and the camera benchmark
//! (60 FPS, heading visible). Noise, drop-outs, outliers and a frozen tracker are drawn from
//! the deterministic [`Rng`], so a seed fixes every frame.

use serde::{Deserialize, Serialize};

use super::rng::Rng;

/// Ultrasound tracker model (thesis §4.1.1: two perpendicular transducers at 30 FPS).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UltrasoundModel {
    /// Frame rate, Hz (30).
    pub rate: f64,
    /// Position noise σ per axis, m (5e-5).
    pub sigma: f64,
    /// Probability that an axis drops a frame (0).
    pub dropout: f64,
    /// Probability that an axis reports an outlier (speckle jump) (0).
    pub outlier_prob: f64,
    /// Outlier size in multiples of σ (10).
    pub outlier_sigmas: f64,
    /// Frozen tracker: between these times (s) both axes repeat their last value.
    pub frozen: Option<[f64; 2]>,
}

impl Default for UltrasoundModel {
    fn default() -> Self {
        UltrasoundModel {
            rate: 30.0,
            sigma: 5e-5,
            dropout: 0.0,
            outlier_prob: 0.0,
            outlier_sigmas: 10.0,
            frozen: None,
        }
    }
}

impl UltrasoundModel {
    /// Validates the model.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.rate.is_finite()
            && self.rate > 0.0
            && self.sigma.is_finite()
            && self.sigma >= 0.0
            && (0.0..1.0).contains(&self.dropout)
            && (0.0..=1.0).contains(&self.outlier_prob)
            && self.outlier_sigmas.is_finite();
        if ok {
            Ok(())
        } else {
            Err(format!("invalid ultrasound model {self:?}"))
        }
    }
}

/// Stateful ultrasound tracker: one call per frame.
#[derive(Debug, Clone)]
pub struct UltrasoundTracker {
    model: UltrasoundModel,
    rng: Rng,
    last: [Option<f64>; 2],
}

/// One tracker reading: per-axis position (None = dropped) and finite-difference velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UltrasoundReading {
    /// x, y, m.
    pub pos: [Option<f64>; 2],
    /// Backward finite-difference velocity per axis, m/s (as in the thesis; very noisy).
    pub vel: [Option<f64>; 2],
}

impl UltrasoundTracker {
    /// A tracker with its own random stream.
    pub fn new(model: UltrasoundModel, seed: u64) -> Self {
        UltrasoundTracker {
            model,
            rng: Rng::new(seed),
            last: [None; 2],
        }
    }

    /// Reads the true position `truth` (m) at time `t`.
    pub fn read(&mut self, t: f64, truth: [f64; 2]) -> UltrasoundReading {
        let m = self.model;
        let dt = 1.0 / m.rate;
        let frozen = m.frozen.is_some_and(|[a, b]| t >= a && t < b);
        let mut out = UltrasoundReading {
            pos: [None; 2],
            vel: [None; 2],
        };
        for (axis, &true_pos) in truth.iter().enumerate() {
            // Draw every random number each frame so that options do not shift the stream.
            let noise = self.rng.normal() * m.sigma;
            let drop = self.rng.chance(m.dropout);
            let outlier = self.rng.chance(m.outlier_prob);
            let sign = if self.rng.chance(0.5) { 1.0 } else { -1.0 };
            if drop {
                continue;
            }
            let value = if frozen && self.last[axis].is_some() {
                self.last[axis].unwrap_or(true_pos)
            } else if outlier {
                true_pos + noise + sign * m.outlier_sigmas * m.sigma
            } else {
                true_pos + noise
            };
            out.vel[axis] = self.last[axis].map(|prev| (value - prev) / dt);
            out.pos[axis] = Some(value);
            self.last[axis] = Some(value);
        }
        out
    }
}

/// Camera benchmark model (60 FPS, 5 µm position noise, heading exact).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraModel {
    /// Frame rate, Hz (60).
    pub rate: f64,
    /// Position noise σ, m (5e-6).
    pub sigma: f64,
}

impl Default for CameraModel {
    fn default() -> Self {
        CameraModel {
            rate: 60.0,
            sigma: 5e-6,
        }
    }
}

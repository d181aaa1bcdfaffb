//! The camera track (unwrapped heading, linear interpolation) and the lag estimate.

use super::benchmark::LagEstimate;
use crate::data::{CameraSample, UltrasoundFrame};

/// Camera track with unwrapped heading, for interpolation.
pub(super) struct Track<'a> {
    cam: &'a [CameraSample],
    phi: Vec<f64>,
}

impl<'a> Track<'a> {
    pub fn new(cam: &'a [CameraSample]) -> Self {
        let mut phi = Vec::with_capacity(cam.len());
        for (i, c) in cam.iter().enumerate() {
            phi.push(match i {
                0 => c.phi,
                _ => phi[i - 1] + crate::estimate::wrap_angle(c.phi - cam[i - 1].phi),
            });
        }
        Track { cam, phi }
    }

    pub fn range(&self) -> (f64, f64) {
        (self.cam[0].t, self.cam[self.cam.len() - 1].t)
    }

    /// (x, y, φ) at t, None outside the camera span.
    pub fn at(&self, t: f64) -> Option<[f64; 3]> {
        let (a, b) = self.range();
        if !(a..=b).contains(&t) {
            return None;
        }
        let i = self
            .cam
            .partition_point(|c| c.t <= t)
            .clamp(1, self.cam.len() - 1);
        let (c0, c1) = (&self.cam[i - 1], &self.cam[i]);
        let s = (t - c0.t) / (c1.t - c0.t);
        let lerp = |u: f64, v: f64| u + s * (v - u);
        Some([
            lerp(c0.x, c1.x),
            lerp(c0.y, c1.y),
            lerp(self.phi[i - 1], self.phi[i]),
        ])
    }
}

/// Sum of squared position differences at lag τ and the sensitivity terms of a
/// Gauss–Newton step: (Σr², Σ r·ċ, Σ ċ·ċ, n).
fn alignment(track: &Track, frames: &[&UltrasoundFrame], tau: f64) -> (f64, f64, f64, usize) {
    let h = 2.0 * (track.cam[1].t - track.cam[0].t);
    let (mut ss, mut rd, mut dd, mut n) = (0.0, 0.0, 0.0, 0);
    for f in frames {
        let t = f.t + tau;
        let (Some(c), Some(cm), Some(cp)) = (track.at(t), track.at(t - h), track.at(t + h)) else {
            continue;
        };
        for (z, k) in [(f.x, 0), (f.y, 1)] {
            if let Some(z) = z {
                let r = z - c[k];
                let d = (cp[k] - cm[k]) / (2.0 * h);
                ss += r * r;
                rd += r * d;
                dd += d * d;
                n += 1;
            }
        }
    }
    (ss, rd, dd, n)
}

/// Estimates the lag over `[−max_lag, max_lag]` from the frames after the transient.
pub(super) fn estimate_lag(
    track: &Track,
    frames: &[&UltrasoundFrame],
    max_lag: f64,
) -> Option<LagEstimate> {
    let step = 0.5 * (track.cam[1].t - track.cam[0].t);
    let k = (max_lag / step).ceil() as i64;
    let mut best: Option<(f64, f64)> = None;
    for i in -k..=k {
        let tau = (i as f64 * step).clamp(-max_lag, max_lag);
        let (ss, _, _, n) = alignment(track, frames, tau);
        if n >= 20 && best.is_none_or(|(_, b)| ss / n as f64 + 1e-300 < b) {
            best = Some((tau, ss / n as f64));
        }
    }
    let mut tau = best?.0;
    for _ in 0..20 {
        let (_, rd, dd, n) = alignment(track, frames, tau);
        if n < 20 || dd <= 0.0 {
            return None;
        }
        // r(τ) = z − c(t+τ), ∂r/∂τ = −ċ: the Gauss–Newton step is Σ r ċ / Σ ċ².
        let dt = (rd / dd).clamp(-step, step);
        tau = (tau + dt).clamp(-max_lag, max_lag);
        if dt.abs() < 1e-7 {
            break;
        }
    }
    let (ss, _, dd, n) = alignment(track, frames, tau);
    let sigma2 = ss / (n.max(2) - 1) as f64;
    Some(LagEstimate {
        lag: tau,
        std_error: (sigma2 / dd).sqrt(),
        residual_rms: (ss / n as f64).sqrt(),
        at_limit: tau.abs() >= max_lag - 1e-9,
        samples: n,
    })
}

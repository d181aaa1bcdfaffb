//! Maps between unconstrained coordinates and the probability simplex of the five SDC
//! weights (model.md §5, notes/crates.md (b)).
//!
//! - Additive log-ratio (ALR): θ ∈ ℝ⁴ ↦ ρ = softmax([θ1, θ2, θ3, θ4, 0]), i.e.
//!   `ρ_i = e^{θ_i} / (1 + Σ_j e^{θ_j})` for i < 5 and `ρ_5 = 1 / (1 + Σ_j e^{θ_j})`.
//!   Bijective onto the open simplex; θ is boxed to `[−THETA_BOX, THETA_BOX]`, so the
//!   smallest weight it reaches is about e^{−24} relative to the largest.
//! - Euclidean projection onto the simplex (sort-based, Duchi et al. 2008): reaches exact
//!   zeros; used by the `projection` parametrisation and wherever a vector must be snapped
//!   onto the simplex.
//!
//! Every map returns weights that are non-negative and sum to 1 within a few ulps
//! (renormalised after the map); the tests hold them to 1e-12.

use crate::model::sdc::Rho;

/// Box on each log-ratio coordinate.
pub const THETA_BOX: f64 = 12.0;

/// Number of free coordinates of the 5-weight simplex.
pub const DIM: usize = 4;

/// Clamps each coordinate to `[−THETA_BOX, THETA_BOX]` (NaN becomes 0).
pub fn clamp_theta(theta: &[f64; DIM]) -> [f64; DIM] {
    theta.map(|v| {
        if v.is_nan() {
            0.0
        } else {
            v.clamp(-THETA_BOX, THETA_BOX)
        }
    })
}

/// Divides by the sum so that Σw = 1 to rounding; exact zeros stay zero.
fn renormalize(w: [f64; 5]) -> [f64; 5] {
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// ALR inverse: ρ = softmax([θ, 0]) of the boxed θ (stable: the largest logit is shifted to 0).
pub fn softmax(theta: &[f64; DIM]) -> [f64; 5] {
    let t = clamp_theta(theta);
    let logits = [t[0], t[1], t[2], t[3], 0.0];
    let m = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    renormalize(logits.map(|l| (l - m).exp()))
}

/// ALR forward map θ_i = ln(ρ_i / ρ_5), with each weight first floored at `floor` (and the
/// vector renormalised) so that vertices and faces of the simplex map to finite, boxed θ.
/// For interior ρ with every weight ≥ `floor` it inverts [`softmax`].
pub fn log_ratio(w: &[f64; 5], floor: f64) -> [f64; DIM] {
    let f = renormalize(w.map(|v| if v.is_finite() { v.max(floor) } else { floor }));
    clamp_theta(&std::array::from_fn(|i| (f[i] / f[4]).ln()))
}

/// Euclidean projection of `v` onto the simplex {w ≥ 0, Σw = 1}.
///
/// Sort descending, find the largest j with `u_j − (Σ_{i≤j} u_i − 1)/j > 0`, shift by
/// `τ = (Σ_{i≤j} u_i − 1)/j` and clip at zero (model.md §5 method 2). Non-finite entries
/// are treated as −∞ (weight zero); an all-non-finite input maps to the uniform weights.
pub fn project(v: &[f64; 5]) -> [f64; 5] {
    if v.iter().all(|x| !x.is_finite()) {
        return [0.2; 5];
    }
    let v = v.map(|x| if x.is_finite() { x } else { f64::NEG_INFINITY });
    let mut u = v;
    u.sort_by(|a, b| b.total_cmp(a));
    let (mut cum, mut tau) = (0.0, 0.0);
    for (j, &uj) in u.iter().enumerate() {
        if !uj.is_finite() {
            break;
        }
        cum += uj;
        let t = (cum - 1.0) / (j + 1) as f64;
        if uj - t > 0.0 {
            tau = t;
        }
    }
    renormalize(v.map(|x| (x - tau).max(0.0)))
}

/// The first four weights as free coordinates of the projection parametrisation.
pub fn to_coordinates(w: &[f64; 5]) -> [f64; DIM] {
    [w[0], w[1], w[2], w[3]]
}

/// Projection parametrisation: x ∈ ℝ⁴ ↦ P([x, 1 − Σx]) (exact zeros reachable).
pub fn from_coordinates(x: &[f64; DIM]) -> [f64; 5] {
    let x = x.map(|v| if v.is_finite() { v } else { 0.0 });
    project(&[x[0], x[1], x[2], x[3], 1.0 - x.iter().sum::<f64>()])
}

/// Builds a validated [`Rho`] from weights produced by the maps above.
pub fn rho(w: [f64; 5]) -> Rho {
    // The maps guarantee finite, non-negative weights summing to 1 within rounding.
    Rho::new(renormalize(w)).unwrap_or(Rho::UNIFORM)
}

/// The points of the regular simplex grid with step 1/`divisions`: all w = k/divisions
/// with non-negative integers k summing to `divisions`; C(divisions + 4, 4) points in
/// lexicographic order (0 divisions → none).
pub fn grid(divisions: u32) -> Vec<[f64; 5]> {
    let n = divisions;
    let mut out = Vec::new();
    if n == 0 {
        return out;
    }
    let d = f64::from(n);
    for a in 0..=n {
        for b in 0..=n - a {
            for c in 0..=n - a - b {
                for e in 0..=n - a - b - c {
                    let f = n - a - b - c - e;
                    out.push([a, b, c, e, f].map(|k| f64::from(k) / d));
                }
            }
        }
    }
    out
}

//! World-frame dynamics f(q, u) and its analytic Jacobian (model.md §1.2 and §4).
//!
//! State q = [x, ẋ, y, ẏ, φ, φ̇] (thesis 4.2.2), internal mm·mg·s units, φ unwrapped.
//! ```text
//! p̈ = (R(φ) b − R(φ) D_t R(φ)ᵀ ṗ) / m,   b = [F − Ffr1 σ(v1), −Ffr2 σ(v2)]
//! φ̈ = (τ − Nv3 φ̇ − Ffr3 σ(φ̇)) / I0,      v = R(φ)ᵀ ṗ,  σ(v) = tanh(v/ε)
//! ```
//! This is thesis eq. 4.2.3 with its typos corrected (model.md §1.3): the surge friction
//! opposes the motion and the damping terms carry cos² where the thesis prints sin².

use super::{Plant, State, StateCov};

/// Generalised force applied to the swimmer: thrust along the body axis and yaw torque
/// (τ0 = [F, 0, τ], thesis eq. 3.2.7), internal units (nN, nN·mm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GeneralizedForce {
    /// Surge thrust F, nN.
    pub force: f64,
    /// Yaw torque τ, nN·mm.
    pub torque: f64,
}

impl GeneralizedForce {
    /// A new generalised force.
    pub const fn new(force: f64, torque: f64) -> Self {
        GeneralizedForce { force, torque }
    }

    /// Converts from SI (N, N·m).
    pub fn from_si(force_n: f64, torque_nm: f64) -> Self {
        GeneralizedForce {
            force: force_n * crate::units::FORCE,
            torque: torque_nm * crate::units::TORQUE,
        }
    }

    /// (N, N·m).
    pub fn to_si(self) -> (f64, f64) {
        (
            self.force / crate::units::FORCE,
            self.torque / crate::units::TORQUE,
        )
    }
}

/// Smoothed sign σ(v) = tanh(v/ε) and its derivative σ'(v) = sech²(v/ε)/ε.
#[inline]
pub fn smooth_sign(v: f64, eps: f64) -> (f64, f64) {
    let t = (v / eps).tanh();
    (t, (1.0 - t * t) / eps)
}

/// Body-frame velocities (v1 surge, v2 sway) from world velocities: v = R(φ)ᵀ ṗ.
#[inline]
pub fn body_velocity(q: &State) -> (f64, f64) {
    let (s, c) = q[4].sin_cos();
    (c * q[1] + s * q[3], -s * q[1] + c * q[3])
}

/// Everything the dynamics and its Jacobian share at one (q, u).
#[derive(Debug, Clone, Copy)]
struct Terms {
    c: f64,
    s: f64,
    v1: f64,
    v2: f64,
    /// b = [F − Ffr1 σ1, −Ffr2 σ2]
    b1: f64,
    b2: f64,
    /// Ffr σ' per axis (local friction stiffness)
    k1: f64,
    k2: f64,
    k3: f64,
    sig3: f64,
}

#[inline]
fn terms(p: &Plant, q: &State, u: GeneralizedForce) -> Terms {
    let (s, c) = q[4].sin_cos();
    let v1 = c * q[1] + s * q[3];
    let v2 = -s * q[1] + c * q[3];
    let (sig1, d1) = smooth_sign(v1, p.v_eps);
    let (sig2, d2) = smooth_sign(v2, p.v_eps);
    let (sig3, d3) = smooth_sign(q[5], p.w_eps);
    Terms {
        c,
        s,
        v1,
        v2,
        b1: u.force - p.ffr[0] * sig1,
        b2: -p.ffr[1] * sig2,
        k1: p.ffr[0] * d1,
        k2: p.ffr[1] * d2,
        k3: p.ffr[2] * d3,
        sig3,
    }
}

/// q̇ = f(q, u) (model.md §1.2).
pub fn f(p: &Plant, q: &State, u: GeneralizedForce) -> State {
    f_from(p, q, u, &terms(p, q, u))
}

#[inline]
fn f_from(p: &Plant, q: &State, u: GeneralizedForce, t: &Terms) -> State {
    // R b − R D_t v  (with v = Rᵀ ṗ), divided by m.
    let g1 = t.b1 - p.xv1 * t.v1;
    let g2 = t.b2 - p.yv2 * t.v2;
    let ax = (t.c * g1 - t.s * g2) / p.m;
    let ay = (t.s * g1 + t.c * g2) / p.m;
    let alpha = (u.torque - p.nv3 * q[5] - p.ffr[2] * t.sig3) / p.i0;
    State::new(q[1], ax, q[3], ay, q[5], alpha)
}

/// Analytic Jacobian ∂f/∂q (model.md §4, smooth-friction form).
pub fn jacobian(p: &Plant, q: &State, u: GeneralizedForce) -> StateCov {
    jacobian_from(p, &terms(p, q, u))
}

/// f(q, u) and ∂f/∂q together, sharing one evaluation of the trigonometric and friction terms
/// (the UKF's sigma points need both at every point).
pub fn f_and_jacobian(p: &Plant, q: &State, u: GeneralizedForce) -> (State, StateCov) {
    let t = terms(p, q, u);
    (f_from(p, q, u, &t), jacobian_from(p, &t))
}

#[inline]
fn jacobian_from(p: &Plant, t: &Terms) -> StateCov {
    let (c, s) = (t.c, t.s);
    // Body-frame damping including the friction stiffness: Dk = diag(Xv1 + k1, Yv2 + k2).
    let d1 = p.xv1 + t.k1;
    let d2 = p.yv2 + t.k2;
    // ∂p̈/∂ṗ = −R diag(d1, d2) Rᵀ / m
    let jxx = -(d1 * c * c + d2 * s * s) / p.m;
    let jxy = -(d1 - d2) * s * c / p.m;
    let jyy = -(d1 * s * s + d2 * c * c) / p.m;
    // ∂p̈/∂φ: with g = b − D_t v (body), p̈ = R g / m,
    // ∂(R g)/∂φ = R S g + R ∂g/∂φ,  ∂v/∂φ = [v2, −v1],  ∂g/∂φ = −diag(d1, d2) [v2, −v1].
    let g1 = t.b1 - p.xv1 * t.v1;
    let g2 = t.b2 - p.yv2 * t.v2;
    let dg1 = -d1 * t.v2;
    let dg2 = d2 * t.v1;
    // R S g = R [−g2, g1]
    let h1 = -g2 + dg1;
    let h2 = g1 + dg2;
    let jxphi = (c * h1 - s * h2) / p.m;
    let jyphi = (s * h1 + c * h2) / p.m;
    let mut j = StateCov::zeros();
    j[(0, 1)] = 1.0;
    j[(1, 1)] = jxx;
    j[(1, 3)] = jxy;
    j[(1, 4)] = jxphi;
    j[(2, 3)] = 1.0;
    j[(3, 1)] = jxy;
    j[(3, 3)] = jyy;
    j[(3, 4)] = jyphi;
    j[(4, 5)] = 1.0;
    j[(5, 5)] = -(p.nv3 + t.k3) / p.i0;
    j
}

/// Input matrix B(q) = ∂f/∂u = [[0,0],[c/m,0],[0,0],[s/m,0],[0,0],[0,1/I0]] (model.md §2.1).
pub fn input_matrix(p: &Plant, q: &State) -> nalgebra::SMatrix<f64, 6, 2> {
    let (s, c) = q[4].sin_cos();
    let mut b = nalgebra::SMatrix::<f64, 6, 2>::zeros();
    b[(1, 0)] = c / p.m;
    b[(3, 0)] = s / p.m;
    b[(5, 1)] = 1.0 / p.i0;
    b
}

/// Affine friction term d(q) of the SDC form (model.md §2.1).
pub fn friction_term(p: &Plant, q: &State) -> State {
    let t = terms(p, q, GeneralizedForce::default());
    // b with F = 0 is exactly the friction part.
    State::new(
        0.0,
        (t.c * t.b1 - t.s * t.b2) / p.m,
        0.0,
        (t.s * t.b1 + t.c * t.b2) / p.m,
        0.0,
        -p.ffr[2] * t.sig3 / p.i0,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::SwimmerParams;

    fn random_state(seed: u64) -> State {
        let mut r = crate::sim::rng::Rng::new(seed);
        State::new(
            r.uniform(-3.0, 3.0),
            r.uniform(-1.0, 1.0),
            r.uniform(-3.0, 3.0),
            r.uniform(-1.0, 1.0),
            r.uniform(-10.0, 10.0),
            r.uniform(-1.0, 1.0),
        )
    }

    #[test]
    fn jacobian_matches_central_differences() {
        for params in [SwimmerParams::default_preset(), SwimmerParams::thesis()] {
            let p = params.to_plant();
            for seed in 0..200 {
                let q = random_state(seed);
                let u = GeneralizedForce::new(3.4, 0.9);
                let j = jacobian(&p, &q, u);
                for k in 0..6 {
                    let h = 1e-6 * (1.0 + q[k].abs());
                    let mut qp = q;
                    let mut qm = q;
                    qp[k] += h;
                    qm[k] -= h;
                    let col = (f(&p, &qp, u) - f(&p, &qm, u)) / (2.0 * h);
                    for i in 0..6 {
                        let scale = 1.0 + j[(i, k)].abs();
                        assert!(
                            (col[i] - j[(i, k)]).abs() / scale < 1e-5,
                            "J[{i},{k}] = {} vs fd {} at seed {seed}",
                            j[(i, k)],
                            col[i]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn world_frame_matches_body_frame_equations() {
        // m(v̇1 − v2 v3) = F − Xv1 v1 − Ffr1 σ1 ; m(v̇2 + v1 v3) = −Yv2 v2 − Ffr2 σ2 (model.md §1.1)
        let p = SwimmerParams::default_preset().to_plant();
        for seed in 0..50 {
            let q = random_state(seed);
            let u = GeneralizedForce::new(2.0, -0.5);
            let qd = f(&p, &q, u);
            let (s, c) = q[4].sin_cos();
            let (v1, v2) = body_velocity(&q);
            let v3 = q[5];
            // body components of the world acceleration
            let a1 = c * qd[1] + s * qd[3];
            let a2 = -s * qd[1] + c * qd[3];
            let (sig1, _) = smooth_sign(v1, p.v_eps);
            let (sig2, _) = smooth_sign(v2, p.v_eps);
            let lhs1 = a1; // = v̇1 − v2 v3
            let lhs2 = a2; // = v̇2 + v1 v3
            assert!((p.m * lhs1 - (u.force - p.xv1 * v1 - p.ffr[0] * sig1)).abs() < 1e-12);
            assert!((p.m * lhs2 - (-p.yv2 * v2 - p.ffr[1] * sig2)).abs() < 1e-12);
            let _ = v3;
        }
    }
}

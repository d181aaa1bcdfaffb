//! The simulator reproduces the true trajectories of the independent golden runs in
//! `shared/data` from the same inputs (position error < 1 µm over 30 s).

use microswim::data::UltrasoundRun;
use microswim::model::{GeneralizedForce, State, integrate::propagate};
use microswim::units;

fn shared(name: &str) -> String {
    let path = microswim::data::golden_dir().join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn max_position_error(name: &str, substep: f64) -> (f64, f64) {
    let run = UltrasoundRun::parse(&shared(name)).unwrap();
    let p = run.header.params().to_plant();
    let t0 = run.frames[0].truth.unwrap();
    let mut q = State::new(
        t0.x * units::LENGTH,
        0.0,
        t0.y * units::LENGTH,
        0.0,
        t0.phi,
        0.0,
    );
    let (mut worst, mut worst_phi) = (0.0f64, 0.0f64);
    for w in run.frames.windows(2) {
        let u = GeneralizedForce::from_si(w[0].force, w[0].torque);
        q = propagate(&p, &q, u, w[1].t - w[0].t, substep);
        let tr = w[1].truth.unwrap();
        let e =
            ((q[0] / units::LENGTH - tr.x).powi(2) + (q[2] / units::LENGTH - tr.y).powi(2)).sqrt();
        worst = worst.max(e);
        worst_phi = worst_phi.max((q[4] - tr.phi).abs());
    }
    (worst, worst_phi)
}

#[test]
fn simulator_reproduces_golden_default_run() {
    let (e, ephi) =
        max_position_error("circle_default.ultrasound.csv", microswim::sim::SIM_SUBSTEP);
    eprintln!(
        "circle_default: max position error {:.3e} m, max heading error {:.3e} rad",
        e, ephi
    );
    assert!(e < 1e-6, "max position error {e} m");
}

#[test]
fn simulator_reproduces_golden_thesis_run() {
    let (e, ephi) = max_position_error("circle_thesis.ultrasound.csv", microswim::sim::SIM_SUBSTEP);
    eprintln!(
        "circle_thesis: max position error {:.3e} m, max heading error {:.3e} rad",
        e, ephi
    );
    assert!(e < 1e-6, "max position error {e} m");
}

/// One-frame prediction error of the estimators' exponential Rosenbrock predictor, started
/// from the golden truth at every frame (the state the filter would ideally hold).
fn one_step_errors(name: &str, substeps: usize) -> (f64, f64) {
    use microswim::model::{integrate::rosenbrock_step, jacobian};
    let run = UltrasoundRun::parse(&shared(name)).unwrap();
    let p = run.header.params().to_plant();
    let (mut worst_pos, mut worst_phi) = (0.0f64, 0.0f64);
    for w in run.frames.windows(2).skip(30) {
        let a = w[0].truth.unwrap();
        let b = w[1].truth.unwrap();
        let mut q =
            microswim::units::state_from_si(&State::new(a.x, a.vx, a.y, a.vy, a.phi, a.omega));
        let u = GeneralizedForce::from_si(w[0].force, w[0].torque);
        let h = (w[1].t - w[0].t) / substeps as f64;
        for _ in 0..substeps {
            let j = jacobian(&p, &q, u);
            q = rosenbrock_step(&p, &q, u, &j, h).q;
        }
        let e =
            ((q[0] / units::LENGTH - b.x).powi(2) + (q[2] / units::LENGTH - b.y).powi(2)).sqrt();
        worst_pos = worst_pos.max(e);
        worst_phi = worst_phi.max((q[4] - b.phi).abs());
    }
    (worst_pos, worst_phi)
}

#[test]
fn estimator_predictor_is_accurate_over_one_frame() {
    for name in [
        "circle_default.ultrasound.csv",
        "circle_thesis.ultrasound.csv",
    ] {
        for n in [1, 2, 4] {
            let (e, ephi) = one_step_errors(name, n);
            eprintln!(
                "{name}: {n} Rosenbrock substep(s): worst one-frame error {:.3e} m, {:.3e} rad",
                e, ephi
            );
            if n == 2 {
                // Three orders below the filter's 10–15 µm error (steady circle, from truth).
                assert!(e < 1e-8, "{name}: one-frame prediction error {e} m");
            }
        }
    }
}

use proptest::prelude::*;

use crate::tuning::simplex::*;

fn assert_on_simplex(w: &[f64; 5]) {
    let s: f64 = w.iter().sum();
    assert!((s - 1.0).abs() <= 1e-12, "sum {s} of {w:?}");
    assert!(w.iter().all(|&v| v >= 0.0 && v.is_finite()), "{w:?}");
}

proptest! {
    #[test]
    fn softmax_lands_on_the_simplex(t in prop::array::uniform4(-40.0f64..40.0)) {
        let w = softmax(&t);
        assert_on_simplex(&w);
        // Boxed: nothing below e^{-24} of the largest weight.
        let max = w.iter().copied().fold(0.0, f64::max);
        prop_assert!(w.iter().all(|&v| v >= max * (-2.0 * THETA_BOX).exp() * 0.999));
    }

    #[test]
    fn log_ratio_inverts_softmax(t in prop::array::uniform4(-6.0f64..6.0)) {
        let back = log_ratio(&softmax(&t), 1e-300);
        for i in 0..DIM {
            prop_assert!((back[i] - t[i]).abs() < 1e-9, "{:?} vs {:?}", back, t);
        }
    }

    #[test]
    fn projection_is_on_simplex_idempotent_and_nearest(
        v in prop::array::uniform5(-3.0f64..3.0),
        u in prop::array::uniform4(-5.0f64..5.0),
    ) {
        let p = project(&v);
        assert_on_simplex(&p);
        let pp = project(&p);
        for i in 0..5 {
            prop_assert!((pp[i] - p[i]).abs() <= 1e-15, "{:?} vs {:?}", pp, p);
        }
        // No other simplex point is closer to v.
        let w = softmax(&u);
        let d = |a: &[f64; 5]| (0..5).map(|i| (a[i] - v[i]).powi(2)).sum::<f64>();
        prop_assert!(d(&p) <= d(&w) + 1e-12);
    }

    #[test]
    fn projection_coordinates_land_on_the_simplex(x in prop::array::uniform4(-2.0f64..2.0)) {
        assert_on_simplex(&from_coordinates(&x));
    }
}

fn close(a: [f64; 5], b: [f64; 5]) {
    assert!(
        (0..5).all(|i| (a[i] - b[i]).abs() <= 1e-15),
        "{a:?} vs {b:?}"
    );
}

#[test]
fn projection_known_cases() {
    close(
        project(&[2.0, 0.0, 0.0, 0.0, 0.0]),
        [1.0, 0.0, 0.0, 0.0, 0.0],
    );
    close(project(&[0.5; 5]), [0.2; 5]);
    close(
        project(&[0.6, 0.6, 0.0, -1.0, 0.0]),
        [0.5, 0.5, 0.0, 0.0, 0.0],
    );
    close(
        project(&[0.3, 0.1, -0.2, 0.0, 0.0]),
        [0.45, 0.25, 0.0, 0.15, 0.15],
    );
    // Non-finite entries get weight zero.
    assert_eq!(
        project(&[f64::NAN, 1.0, 0.0, 0.0, 0.0]),
        [0.0, 1.0, 0.0, 0.0, 0.0]
    );
    assert_eq!(project(&[f64::NAN; 5]), [0.2; 5]);
    // Points on the simplex, exact zeros included, are fixed.
    let w = [0.0, 0.6, 0.0, 0.4, 0.0];
    assert_eq!(project(&w), w);
}

#[test]
fn softmax_of_zero_is_uniform_and_vertices_are_reached() {
    assert_eq!(softmax(&[0.0; 4]), [0.2; 5]);
    let w = softmax(&[THETA_BOX + 5.0, -THETA_BOX, -THETA_BOX, -THETA_BOX]);
    assert!(w[0] > 1.0 - 1e-5 && w[0] < 1.0);
    let w = softmax(&[-THETA_BOX; 4]);
    assert!(w[4] > 1.0 - 1e-4);
    // A vertex maps to a finite, boxed θ.
    let t = log_ratio(&[0.0, 1.0, 0.0, 0.0, 0.0], 1e-3);
    assert!(t.iter().all(|v| v.is_finite() && v.abs() <= THETA_BOX));
    assert!(t[1] > 6.0);
}

#[test]
fn grid_counts_and_membership() {
    assert!(grid(0).is_empty());
    assert_eq!(grid(1).len(), 5);
    assert_eq!(grid(3).len(), 35);
    assert_eq!(grid(4).len(), 70);
    assert_eq!(grid(20).len(), 10_626); // C(24, 4), model.md §5 step 0.05
    for w in grid(4) {
        assert_on_simplex(&w);
        assert!(
            w.iter()
                .all(|&v| (v * 4.0 - (v * 4.0).round()).abs() < 1e-12)
        );
    }
    let g = grid(2);
    let mut dedup = g.clone();
    dedup.dedup();
    assert_eq!(dedup.len(), g.len());
}

#[test]
fn rho_from_maps_is_valid() {
    let r = rho(softmax(&[1.0, -2.0, 0.5, 3.0]));
    assert_on_simplex(&r.weights());
    let r = rho([0.0, 0.6, 0.0, 0.4, 0.0]);
    assert_eq!(r.weights(), [0.0, 0.6, 0.0, 0.4, 0.0]);
}

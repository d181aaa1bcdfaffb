//! Tests of the control layer.

mod api;
mod closed_loop;
mod feedback;
mod identities;
mod reference;

use crate::model::{GeneralizedForce, Plant, State, SwimmerParams, dynamics};

/// The default preset in internal units (friction on).
pub(super) fn plant() -> Plant {
    SwimmerParams::default_preset().to_plant()
}

/// One classical RK4 step of the plant with the input held.
pub(super) fn rk4(p: &Plant, q: &State, u: GeneralizedForce, h: f64) -> State {
    let k1 = dynamics::f(p, q, u);
    let k2 = dynamics::f(p, &(q + 0.5 * h * k1), u);
    let k3 = dynamics::f(p, &(q + 0.5 * h * k2), u);
    let k4 = dynamics::f(p, &(q + h * k3), u);
    q + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
}

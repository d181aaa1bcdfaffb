//! Tests of the control layer.

mod reference;

use crate::model::{Plant, SwimmerParams};

/// The default preset in internal units (friction on).
pub(super) fn plant() -> Plant {
    SwimmerParams::default_preset().to_plant()
}

//! ρ-weight fitting (thesis Table 6, model.md §5).
//!
//! In progress: the simplex maps the optimiser will work in.
//!
//! | module | what it holds |
//! |---|---|
//! | [`simplex`] | log-ratio / softmax and projection maps, the simplex grid |

pub mod simplex;

#[cfg(test)]
mod tests;

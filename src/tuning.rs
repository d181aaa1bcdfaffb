//! ρ-weight fitting (in progress)

//! estimate (in progress)

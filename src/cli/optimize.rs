//! `microswim optimize` (in progress)

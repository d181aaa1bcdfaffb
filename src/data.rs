//! Recorded-run CSV format (in progress)

//! Unit tests of the tuning module.

mod simplex;

//! # microswim
//!
//! State estimation and tracking control for an acoustic bubble-powered micro-swimmer
//! tracked by ultrasound (x and y from two transducers at 30 frames/s, heading unseen).
//!
//! ## Layout
//! | module | layer | what it holds |
//! |---|---|---|
//! | [`units`] | core | SI ↔ internal mm·mg·s conversions |
//! | [`model`] | core | parameters and presets, world-frame dynamics f(q,u) and Jacobian, SDC factorisations, propulsion and input switch |
//! | [`linalg`] | core | continuous algebraic Riccati solver, Lyapunov solver, discretisation |
//! | [`estimate`] | core | `Estimator` trait, SDC estimator, EKF |
//! | [`control`] | core | tracking controller (thesis §5.1 / App. A), reference trajectories |
//! | [`sim`] | core | stiff-safe plant integration, sensor models, scenarios |
//! | [`ids`] | core | `SessionId`, `JobId`, `Seq`: ids and frame positions as types |
//! | [`data`] | core | the recorded-run CSV format of `shared/data` (parsing only, no I/O) |
//! | [`session`] | service | per-swimmer sessions (estimator + controller) and the capped, expiring registry |
//! | [`api`] | service | REST and WebSocket routes, wire DTOs, RFC 9457 problems, OpenAPI |
//! | [`jobs`] | service | background ρ-fitting jobs: bounded queue, concurrency limit, blocking pool |
//! | [`metrics`] | service | Prometheus metrics |
//! | [`config`] | service | service settings (file, environment, flags) |
//! | [`app`] | service | router, middleware, graceful shutdown |
//! | [`store`] | service | durable sessions: SQLite file, group-commit writer, CSV/NDJSON export, replay |
//!
//! The core has no async, no HTTP, no clock and no I/O: time and inputs are arguments.
//! Dependencies point inward only; the core never imports the service layers.
//!
//! ## Symbols
//! q = [x, ẋ, y, ẏ, φ, φ̇] the state; u = (F, τ) the generalised force; P the state
//! covariance; Q process-noise spectral density; R measurement covariance; ρ the SDC weights;
//! α the prescribed degree of stability.

#![allow(non_snake_case)]

pub mod control;
pub mod data;
pub mod estimate;
pub mod eval;
pub mod ids;
pub mod linalg;
pub mod model;
pub mod schema;
pub mod sim;
pub mod store;
pub mod tuning;
pub mod units;

pub mod cli;

pub mod api;
pub mod app;
pub mod auth;
pub mod config;
pub mod jobs;
pub mod metrics;
pub mod session;

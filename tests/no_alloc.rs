#![allow(unsafe_code)] // a counting global allocator needs `unsafe impl GlobalAlloc`
//! The per-measurement path allocates nothing: a counting global allocator watches
//! `Estimator::step` of both estimators (and the SDRE mode with its CARE solve).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use microswim::data::UltrasoundRun;
use microswim::estimate::{
    AppliedInput, Estimator, EstimatorConfig, InitialState, Measurement, SdcConfig, SdcMode,
    UkfConfig,
};
use microswim::eval;

struct Counting;

thread_local! {
    // Per thread, so that tests running in parallel do not count each other's allocations.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn allocations() -> usize {
    ALLOCS.with(Cell::get)
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn estimator_steps_do_not_allocate() {
    let text = std::fs::read_to_string(
        microswim::data::golden_dir().join("circle_default.ultrasound.csv"),
    )
    .unwrap();
    let run = UltrasoundRun::parse(&text).unwrap();
    let (params, [ekf, sdc], init) = eval::default_setup(&run);
    let EstimatorConfig::Sdc(s) = sdc.clone() else {
        unreachable!()
    };
    let care = EstimatorConfig::Sdc(SdcConfig {
        mode: SdcMode::Care,
        ..s
    });
    // The UKF, and a heading bank (σ_φ = π) of EKFs: the bank allocates its members once,
    // at construction, and nothing per step, before or after it collapses.
    let ukf = EstimatorConfig::Ukf(UkfConfig {
        filter: *ekf.filter(),
        ..UkfConfig::default()
    });
    for cfg in [ekf.clone(), sdc, care, ukf] {
        let mut est = cfg.build(&params, &init).unwrap();
        let mut u = AppliedInput::default();
        let frames: Vec<_> = run
            .frames
            .iter()
            .map(|f| {
                (
                    f.t,
                    f.force,
                    f.torque,
                    Measurement {
                        x: f.x,
                        y: f.y,
                        vx: None,
                        vy: None,
                    },
                )
            })
            .collect();
        let before = allocations();
        for (t, force, torque, z) in &frames {
            let e = est.step(*t, u, z).unwrap();
            std::hint::black_box(e);
            u = AppliedInput {
                force: *force,
                torque: *torque,
            };
        }
        let after = allocations();
        assert_eq!(
            after - before,
            0,
            "{:?}: {} allocations in {} steps",
            cfg.kind(),
            after - before,
            frames.len()
        );
    }
}

#[test]
fn a_heading_bank_does_not_allocate_per_step() {
    let text = std::fs::read_to_string(
        microswim::data::golden_dir().join("mismatch_public.ultrasound.csv"),
    )
    .unwrap();
    let run = UltrasoundRun::parse(&text).unwrap();
    let (params, [ekf, _], init) = eval::default_setup(&run);
    let init = InitialState {
        sigma_phi: std::f64::consts::PI,
        ..init
    };
    let mut est = ekf.build(&params, &init).unwrap();
    let mut u = AppliedInput::default();
    let before = allocations();
    let mut collapsed_at = None;
    for (k, f) in run.frames.iter().enumerate() {
        let z = Measurement {
            x: f.x,
            y: f.y,
            vx: None,
            vy: None,
        };
        std::hint::black_box(est.step(f.t, u, &z).unwrap());
        if let microswim::estimate::AnyEstimator::Bank(b) = &est
            && b.collapsed()
            && collapsed_at.is_none()
        {
            collapsed_at = Some(k);
        }
        u = AppliedInput {
            force: f.force,
            torque: f.torque,
        };
    }
    let after = allocations();
    assert!(collapsed_at.is_some(), "the bank never collapsed");
    // Collapsing drops the other members (frees, never allocates).
    assert_eq!(after - before, 0, "{} allocations", after - before);
}

#[test]
fn robust_wrapper_without_rewind_does_not_allocate_per_frame() {
    use microswim::estimate::robust::{RobustConfig, RobustEstimator};
    let text = std::fs::read_to_string(
        microswim::data::golden_dir().join("circle_default.ultrasound.csv"),
    )
    .unwrap();
    let run = UltrasoundRun::parse(&text).unwrap();
    let (params, configs, init) = eval::default_setup(&run);
    let robust = RobustConfig {
        rewind_frames: 0,
        ..RobustConfig::default()
    };
    for cfg in configs {
        let mut est = RobustEstimator::new(&params, &cfg, &init, robust).unwrap();
        let frames: Vec<_> = run
            .frames
            .iter()
            .map(|f| {
                (
                    f.t,
                    f.force,
                    f.torque,
                    Measurement {
                        x: f.x,
                        y: f.y,
                        vx: None,
                        vy: None,
                    },
                )
            })
            .collect();
        let mut u = AppliedInput::default();
        // Let the bounded histories fill to capacity first.
        for (t, force, torque, z) in &frames[..60] {
            est.step(*t, u, z).unwrap();
            u = AppliedInput {
                force: *force,
                torque: *torque,
            };
        }
        let before = allocations();
        for (t, force, torque, z) in &frames[60..] {
            std::hint::black_box(est.step(*t, u, z).unwrap());
            u = AppliedInput {
                force: *force,
                torque: *torque,
            };
        }
        let n = allocations() - before;
        assert_eq!(
            n,
            0,
            "{:?}: {n} allocations in {} robust steps",
            cfg.kind(),
            frames.len() - 60
        );
    }
}

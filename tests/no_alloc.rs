#![allow(unsafe_code)] // a counting global allocator needs `unsafe impl GlobalAlloc`
//! The per-measurement path allocates nothing: a counting global allocator watches
//! `Estimator::step` of both estimators (and the SDRE mode with its CARE solve).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use microswim::data::UltrasoundRun;
use microswim::estimate::{
    AppliedInput, Estimator, EstimatorConfig, Measurement, SdcConfig, SdcMode,
};
use microswim::eval;

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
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
    let dir = std::env::var("MICROSWIM_SHARED")
        .unwrap_or_else(|_| format!("{}/../shared", env!("CARGO_MANIFEST_DIR")));
    let text =
        std::fs::read_to_string(format!("{dir}/data/circle_default.ultrasound.csv")).unwrap();
    let run = UltrasoundRun::parse(&text).unwrap();
    let (params, [ekf, sdc], init) = eval::default_setup(&run);
    let EstimatorConfig::Sdc(s) = sdc.clone() else {
        unreachable!()
    };
    let care = EstimatorConfig::Sdc(SdcConfig {
        mode: SdcMode::Care,
        ..s
    });
    for cfg in [ekf, sdc, care] {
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
        let before = ALLOCS.load(Ordering::SeqCst);
        for (t, force, torque, z) in &frames {
            let e = est.step(*t, u, z).unwrap();
            std::hint::black_box(e);
            u = AppliedInput {
                force: *force,
                torque: *torque,
            };
        }
        let after = ALLOCS.load(Ordering::SeqCst);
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

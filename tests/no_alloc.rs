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

/// The binary stream's codec: reading a frame (layout, then the JSON path's validation),
/// building the reply and writing it allocate nothing per frame once the encoder's buffer
/// exists (the answers are dropped as the socket writes them); the JSON path's parse and
/// encode, for comparison, allocate a few times per frame.
#[test]
fn the_binary_codec_does_not_allocate_per_frame() {
    use microswim::api::dto::EstimateReply;
    use microswim::api::dto::binary::{ReplyEncoder, decode_frame, encode_frame};
    use microswim::api::dto::frame::{AppliedDto, FrameDto};
    let text = std::fs::read_to_string(
        microswim::data::golden_dir().join("circle_default.ultrasound.csv"),
    )
    .unwrap();
    let run = UltrasoundRun::parse(&text).unwrap();
    let spec = microswim::api::dto::CreateSession::default()
        .resolve()
        .unwrap();
    let session =
        microswim::session::Session::new(microswim::ids::SessionId::random(), spec).unwrap();
    let metrics = microswim::metrics::Metrics::new().unwrap();
    // The frames as a client sends them, and what the session made of each (outside the
    // count: the step itself is the estimator's, counted above).
    let mut frames = Vec::new();
    let mut outputs = Vec::new();
    for (k, f) in run.frames.iter().enumerate().take(300) {
        let dto = FrameDto {
            t: f.t,
            x: f.x,
            y: f.y,
            vx: None,
            vy: None,
            applied: Some(AppliedDto {
                force: Some(f.force),
                torque: Some(f.torque),
                amplitudes: None,
            }),
        };
        let bytes = encode_frame(Some(k as u64), &dto).unwrap();
        let (out, _) = session.step(&dto.validate().unwrap(), &metrics).unwrap();
        frames.push(bytes);
        outputs.push(out);
    }
    let mut encoder = ReplyEncoder::new();
    drop(encoder.estimate(None, &EstimateReply::new(&outputs[0], false)));
    let before = allocations();
    let mut written = 0;
    for (bytes, out) in frames.iter().zip(&outputs) {
        let (seq, dto) = decode_frame(bytes).unwrap();
        let input = dto.validate().unwrap();
        std::hint::black_box(&input);
        let answer = encoder.estimate(seq, &EstimateReply::new(out, false));
        written += answer.len();
        drop(std::hint::black_box(answer));
    }
    let binary = allocations() - before;
    let gated = outputs
        .iter()
        .filter(|o| !EstimateReply::new(o, false).diagnostics.gated.is_empty())
        .count();
    // The JSON path's parse and encode of the same frames (ws.rs: `parse_json`, `encode`).
    let messages: Vec<String> = frames
        .iter()
        .map(|b| {
            let (seq, dto) = decode_frame(b).unwrap();
            let mut v = serde_json::to_value(dto).unwrap();
            v["op"] = "frame".into();
            v["seq"] = seq.into();
            v.to_string()
        })
        .collect();
    let before = allocations();
    for (msg, out) in messages.iter().zip(&outputs) {
        let req: microswim::api::dto::FrameMessage =
            microswim::api::problem::parse_json(msg.as_bytes()).unwrap();
        let reply = microswim::api::dto::ws::WsEstimate {
            seq: req.seq,
            reply: EstimateReply::new(out, false),
        };
        std::hint::black_box(serde_json::to_vec(&reply).unwrap());
    }
    let json = allocations() - before;
    eprintln!(
        "{} frames ({gated} with a gated channel): binary codec {binary} allocations \
         ({written} bytes written), JSON parse + encode {json}",
        frames.len()
    );
    assert!(gated > 0, "the frames exercise a gated reply");
    assert_eq!(
        binary,
        0,
        "{binary} allocations in {} binary frames",
        frames.len()
    );
}

//! What the stream's encoding costs per frame (criterion). `cargo bench --bench wire`.
//!
//! One frame in and its answer out, as `api/ws.rs` does it, without the socket and the step:
//!
//! * `wire_json`: parse the JSON `frame` message (`parse_json::<FrameMessage>`), validate it,
//!   build the reply and write the JSON `estimate` (the server's `encode`: one `Vec`, then a
//!   `String`).
//! * `wire_binary`: read the 80-byte binary frame (`binary::decode_frame`), validate it, build
//!   the reply and write the binary `estimate` (`ReplyEncoder`).
//!
//! The frames and the step outputs are circle_default's first 300 frames stepped by an EKF
//! session (no store); each iteration takes the next frame, so the numbers vary as a run's do.

use criterion::{Criterion, criterion_group, criterion_main};
use microswim::api::dto::binary::{self, ReplyEncoder};
use microswim::api::dto::frame::{AppliedDto, FrameDto};
use microswim::api::dto::ws::{WsEstimate, WsServerMessage};
use microswim::api::dto::{EstimateReply, FrameMessage, Frames};
use microswim::data::UltrasoundRun;
use microswim::session::StepOutput;

/// The frames as binary and as JSON messages, and what the session made of each.
fn setup() -> (Vec<[u8; binary::FRAME_LEN]>, Vec<String>, Vec<StepOutput>) {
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
    let (mut bin, mut json, mut out) = (Vec::new(), Vec::new(), Vec::new());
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
        bin.push(binary::encode_frame(Some(k as u64), &dto).unwrap());
        let mut v = serde_json::to_value(dto).unwrap();
        v["op"] = "frame".into();
        v["seq"] = k.into();
        json.push(v.to_string());
        out.push(session.step(&dto.validate().unwrap(), &metrics).unwrap().0);
    }
    (bin, json, out)
}

fn bench_wire(c: &mut Criterion) {
    let (bin, json, out) = setup();
    let n = out.len();
    let mut k = 0;
    c.bench_function("wire_json", |b| {
        b.iter(|| {
            k = (k + 1) % n;
            let req: FrameMessage =
                microswim::api::problem::parse_json(json[k].as_bytes()).unwrap();
            let seq = req.seq;
            let Frames::Single(input) = req.into_frames(1024).unwrap() else {
                unreachable!()
            };
            std::hint::black_box(&input);
            let answer = WsServerMessage::Estimate(WsEstimate {
                seq,
                reply: EstimateReply::new(&out[k], false),
            });
            let mut buf = Vec::with_capacity(2048);
            serde_json::to_writer(&mut buf, &answer).unwrap();
            std::hint::black_box(String::from_utf8(buf).unwrap())
        })
    });
    let mut encoder = ReplyEncoder::new();
    c.bench_function("wire_binary", |b| {
        b.iter(|| {
            k = (k + 1) % n;
            let (seq, dto) = binary::decode_frame(&bin[k]).unwrap();
            let input = dto.validate().unwrap();
            std::hint::black_box(&input);
            std::hint::black_box(encoder.estimate(seq, &EstimateReply::new(&out[k], false)))
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(60)
        .measurement_time(std::time::Duration::from_secs(3))
        .warm_up_time(std::time::Duration::from_secs(1));
    targets = bench_wire
}
criterion_main!(benches);

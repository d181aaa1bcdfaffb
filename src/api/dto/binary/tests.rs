use serde_json::{Value, json};

use super::*;
use crate::api::dto::ws::WsEstimate;
use crate::api::problem::ApiError;
use crate::session::FrameInput;

/// What the server does with a binary frame's bytes before stepping it: the layout, then
/// the JSON path's validation.
fn server_reads(b: &[u8]) -> Result<(Option<u64>, FrameInput), ApiError> {
    let (seq, f) = decode_frame(b)?;
    Ok((seq, f.validate()?))
}

fn field_of(e: &ApiError) -> &str {
    &e.problem.errors[0].field
}

fn kind_of(e: &ApiError) -> &str {
    &e.problem.kind
}

fn frame(t: f64) -> FrameDto {
    FrameDto {
        t,
        x: Some(3.6e-3),
        y: Some(1.7e-3),
        vx: None,
        vy: Some(-2.5e-5),
        applied: Some(AppliedDto {
            force: Some(3.433e-9),
            torque: Some(-9.44e-13),
            amplitudes: None,
        }),
    }
}

fn amplitudes(fwd: f64, ccw: f64, cw: f64) -> Option<AppliedDto> {
    Some(AppliedDto {
        force: None,
        torque: None,
        amplitudes: Some(AmplitudesDto { fwd, ccw, cw }),
    })
}

#[test]
fn frames_round_trip_in_every_shape() {
    let full = FrameDto {
        t: 12.5,
        x: Some(1e-3),
        y: Some(2e-3),
        vx: Some(3e-5),
        vy: Some(-4e-5),
        applied: amplitudes(1e-6, 2e-6, 0.0),
    };
    let shapes = [
        (Some(7), frame(0.25)),
        (None, frame(0.5)),
        (Some(u64::MAX), full),
        (
            Some(0),
            FrameDto {
                t: 1.0,
                x: None,
                y: None,
                vx: None,
                vy: None,
                applied: None,
            },
        ),
        (
            Some(3),
            FrameDto {
                t: -0.0,
                x: None,
                y: Some(-0.0),
                vx: None,
                vy: None,
                applied: None,
            },
        ),
    ];
    for (seq, f) in shapes {
        let b = encode_frame(seq, &f).unwrap();
        let (got_seq, got) = decode_frame(&b).unwrap();
        assert_eq!(got_seq, seq);
        assert_eq!(got, f);
        // Bit for bit (−0.0 stays −0.0).
        assert_eq!(got.t.to_bits(), f.t.to_bits());
        assert_eq!(got.y.map(f64::to_bits), f.y.map(f64::to_bits));
        assert_eq!(frame_seq(&b), seq);
        // The same frame over JSON validates to the same input.
        let json = serde_json::to_vec(&f).unwrap();
        let via_json = crate::api::problem::parse_json::<crate::api::dto::FrameMessage>(&json)
            .unwrap()
            .into_frames(1)
            .unwrap();
        let crate::api::dto::Frames::Single(via_json) = via_json else {
            panic!()
        };
        assert_eq!(server_reads(&b).unwrap().1, via_json);
    }
}

#[test]
fn a_frame_the_layout_cannot_hold_is_not_encoded() {
    let mut f = frame(1.0);
    f.applied = Some(AppliedDto {
        force: Some(1e-9),
        torque: None,
        amplitudes: None,
    });
    assert_eq!(encode_frame(None, &f).unwrap_err().field, "applied");
}

#[test]
fn a_truncated_frame_names_the_first_member_it_lacks() {
    let force = encode_frame(Some(1), &frame(1.0)).unwrap();
    let mut amps = frame(1.0);
    amps.applied = amplitudes(1e-6, 0.0, 2e-6);
    let amps = encode_frame(Some(1), &amps).unwrap();
    let expect = |len: usize, amplitudes: bool| match len {
        0 => "type",
        1 => "flags",
        2 => "applied",
        3..8 => "reserved",
        8..16 => "seq",
        16..24 => "t",
        24..32 => "x",
        32..40 => "y",
        40..48 => "vx",
        48..56 => "vy",
        56..64 if amplitudes => "applied.amplitudes.fwd",
        64..72 if amplitudes => "applied.amplitudes.ccw",
        72..80 if amplitudes => "applied.amplitudes.cw",
        56..64 => "applied.force",
        64..72 => "applied.torque",
        _ => "applied",
    };
    for (b, is_amps) in [(&force, false), (&amps, true)] {
        for len in 0..FRAME_LEN {
            let e = ApiError::from(decode_frame(&b[..len]).unwrap_err());
            assert_eq!(field_of(&e), expect(len, is_amps), "{len} bytes");
            assert_eq!(kind_of(&e), "urn:microswim:problem:invalid-field");
            assert_eq!(e.status, 422);
            assert!(
                e.problem.detail.contains("truncated"),
                "{}",
                e.problem.detail
            );
        }
    }
    // The error echoes the seq once its bytes are there.
    assert_eq!(frame_seq(&force[..15]), None);
    assert_eq!(frame_seq(&force[..16]), Some(1));
}

#[test]
fn an_oversized_frame_is_refused_as_a_whole() {
    let b = encode_frame(Some(1), &frame(1.0)).unwrap();
    for extra in [1, 8, 100] {
        let mut long = b.to_vec();
        long.extend(std::iter::repeat_n(0, extra));
        let e = decode_frame(&long).unwrap_err();
        assert_eq!(e.field, "body");
        assert!(e.message.contains(&format!("{}", FRAME_LEN + extra)));
    }
}

#[test]
fn non_finite_values_are_refused_by_the_json_paths_rule_naming_the_field() {
    let base = encode_frame(Some(9), &frame(1.0)).unwrap();
    let mut amps = frame(1.0);
    amps.applied = amplitudes(1e-6, 1e-6, 1e-6);
    let amps = encode_frame(Some(9), &amps).unwrap();
    let mut all = frame(1.0);
    all.vx = Some(0.0);
    let all = encode_frame(Some(9), &all).unwrap();
    let cases = [
        (&all, 16, "t"),
        (&all, 24, "x"),
        (&all, 32, "y"),
        (&all, 40, "vx"),
        (&base, 48, "vy"),
        (&base, 56, "applied.force"),
        (&base, 64, "applied.torque"),
        (&amps, 56, "applied.amplitudes.fwd"),
        (&amps, 64, "applied.amplitudes.ccw"),
        (&amps, 72, "applied.amplitudes.cw"),
    ];
    for (b, at, field) in cases {
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let mut m = *b;
            m[at..at + 8].copy_from_slice(&bad.to_le_bytes());
            // The layout is fine: the value is the validation's to refuse.
            assert!(decode_frame(&m).is_ok());
            let e = server_reads(&m).unwrap_err();
            assert_eq!(field_of(&e), field, "{bad} at {at}");
            assert_eq!(kind_of(&e), "urn:microswim:problem:non-finite-number");
            // The very problem the JSON path's rule gives.
            let mut dto = decode_frame(&m).unwrap().1;
            dto.t = if field == "t" { bad } else { dto.t };
            assert_eq!(e.problem, dto.validate().unwrap_err().problem);
        }
    }
    // A negative amplitude: the same rule as over JSON.
    let mut neg = frame(1.0);
    neg.applied = amplitudes(1e-6, 0.0, -1e-6);
    let e = server_reads(&encode_frame(None, &neg).unwrap()).unwrap_err();
    let json = serde_json::to_vec(&neg).unwrap();
    let via_json = crate::api::problem::parse_json::<crate::api::dto::FrameMessage>(&json)
        .unwrap()
        .into_frames(1)
        .unwrap_err();
    assert_eq!(field_of(&e), "applied.amplitudes.cw");
    assert_eq!(e.problem, via_json.problem);
}

#[test]
fn layout_errors_name_the_field() {
    let b = encode_frame(Some(1), &frame(1.0)).unwrap();
    let with = |at: usize, v: u8| {
        let mut m = b;
        m[at] = v;
        decode_frame(&m).unwrap_err().field
    };
    assert_eq!(with(0, 0x02), "type");
    assert_eq!(with(0, kind::ESTIMATE), "type");
    assert_eq!(with(1, b[1] | 1 << 5), "flags");
    assert_eq!(with(1, b[1] | 1 << 7), "flags");
    assert_eq!(with(2, 3), "applied");
    for at in 3..8 {
        assert_eq!(with(at, 1), "reserved");
    }
    // A member written but not flagged is refused, not ignored.
    assert_eq!(with(1, b[1] & !frame_flag::X), "x");
    assert_eq!(with(1, b[1] & !frame_flag::Y), "y");
    assert_eq!(with(1, b[1] & !frame_flag::VY), "vy");
    assert_eq!(with(1, b[1] & !frame_flag::SEQ), "seq");
    assert_eq!(with(41, 1), "vx");
    // Kind 0 with the slots written; kind 1 with the third slot written.
    assert_eq!(with(2, applied_kind::NONE), "applied");
    assert_eq!(with(75, 1), "applied");
    // The seq is echoed when flagged, whatever else is wrong.
    let mut m = b;
    m[0] = 9;
    assert_eq!(frame_seq(&m), None);
    m = b;
    m[4] = 1;
    assert_eq!(frame_seq(&m), Some(1));
}

/// A reply with every optional member present and every number distinct.
fn full_reply() -> EstimateReply {
    let mut k = 0.0;
    let mut next = move || {
        k += 1.0;
        1.0 + k / 64.0
    };
    let command = CommandDto {
        source: CommandSourceDto::ControllerFailed,
        force: next(),
        torque: next(),
        sign: TorqueSignDto::Cw,
        torque_gate: TorqueGateDto::Hysteresis,
        amplitudes: AmplitudesDto {
            fwd: next(),
            ccw: next(),
            cw: next(),
        },
        frequencies: FrequenciesDto {
            fwd: next(),
            ccw: next(),
            cw: next(),
        },
        saturated: SaturationDto {
            thrust_clipped_negative: true,
            fwd: false,
            ccw: true,
            cw: true,
        },
        // The reference point is JSON only.
        tracking: Some(TrackingDto {
            reference: None,
            position_error: next(),
            heading_error: next(),
            thrust_clipped: true,
        }),
    };
    let gain = |value: f64, sigma: f64| {
        Some(GainEstimate {
            value,
            sigma,
            nominal_weight: 0.5 * sigma,
        })
    };
    EstimateReply {
        t: next(),
        frame: 1234,
        estimate: EstimateDto {
            x: next(),
            y: next(),
            phi: next(),
            phi_unwrapped: next(),
            vx: next(),
            vy: next(),
            omega: next(),
            std: StdDto {
                x: next(),
                y: next(),
                phi: next(),
                vx: next(),
                vy: next(),
                omega: next(),
            },
            covariance: Some(std::array::from_fn(|i| {
                std::array::from_fn(|j| -((6 * i + j) as f64) - 0.5)
            })),
            heading_observable: true,
            calibration: Some(CalibrationEstimate {
                thrust: gain(next(), next()),
                torque: gain(next(), next()),
                drag: gain(next(), next()),
                friction: gain(next(), next()),
            }),
        },
        command,
        diagnostics: DiagnosticsDto {
            nis: next(),
            nis_dof: 3,
            channels: ChannelsDto {
                x: ChannelOutcomeDto::Gated,
                y: ChannelOutcomeDto::Reacquired,
                vx: ChannelOutcomeDto::Accepted,
                vy: ChannelOutcomeDto::Gated,
            },
            gated: GatedDto::of(ChannelsDto {
                x: ChannelOutcomeDto::Gated,
                y: ChannelOutcomeDto::Reacquired,
                vx: ChannelOutcomeDto::Accepted,
                vy: ChannelOutcomeDto::Gated,
            }),
            normalized_innovation: InnovationDto {
                x: Some(next()),
                y: Some(next()),
                vx: Some(next()),
                vy: Some(next()),
            },
            gain: GainDto::SdcCare,
            care: Some(CareDto {
                iterations: 17,
                residual: next(),
                warm: true,
            }),
            care_fallback: true,
            care_fallbacks: 5,
            noise_scale: next(),
            fading: next(),
            applied: AppliedOutDto {
                force: next(),
                torque: next(),
                source: AppliedSourceDto::LastCommand,
            },
            health: HealthDto::Diverged,
            revised: true,
            reset: Some(ResetReasonDto::NisExplosion),
            nis_window: NisWindowDto {
                mean: next(),
                lower: next(),
                upper: Some(next()),
                dof: 40,
                consistent: true,
            },
            stale: StaleDto { x: true, y: false },
            implausible: ImplausibleDto {
                x: false,
                y: true,
                velocity: true,
            },
            controller_error: Some("reference infeasible: ω × r > v_max (ü)".into()),
        },
    }
}

/// A reply with every optional member absent and the first code of every enumeration.
fn bare_reply() -> EstimateReply {
    let mut r = full_reply();
    r.estimate.covariance = None;
    r.estimate.calibration = None;
    r.estimate.heading_observable = false;
    r.command.tracking = None;
    r.command.source = CommandSourceDto::None;
    r.command.sign = TorqueSignDto::Ccw;
    r.command.torque_gate = TorqueGateDto::Active;
    r.command.saturated = SaturationDto {
        thrust_clipped_negative: false,
        fwd: false,
        ccw: false,
        cw: false,
    };
    let d = &mut r.diagnostics;
    d.channels = ChannelsDto {
        x: ChannelOutcomeDto::Absent,
        y: ChannelOutcomeDto::Absent,
        vx: ChannelOutcomeDto::Absent,
        vy: ChannelOutcomeDto::Absent,
    };
    d.gated = GatedDto::of(d.channels);
    d.normalized_innovation = InnovationDto {
        x: None,
        y: None,
        vx: None,
        vy: None,
    };
    d.gain = GainDto::UpdateOnly;
    d.care = None;
    d.care_fallback = false;
    d.applied.source = AppliedSourceDto::Frame;
    d.health = HealthDto::Ok;
    d.reset = None;
    d.revised = false;
    d.nis_window.upper = None;
    d.nis_window.consistent = false;
    d.stale = StaleDto { x: false, y: false };
    d.implausible = ImplausibleDto {
        x: false,
        y: false,
        velocity: false,
    };
    d.controller_error = None;
    r
}

/// `full_reply` with only some gains calibrated and a CARE but no tracking.
fn partial_reply() -> EstimateReply {
    let mut r = full_reply();
    r.estimate.covariance = None;
    if let Some(c) = &mut r.estimate.calibration {
        c.drag = None;
        c.friction = None;
    }
    r.command.tracking = None;
    r.diagnostics.normalized_innovation.vy = None;
    r
}

fn overloaded(seq: Option<u64>, command: CommandDto) -> WsOverloaded {
    WsOverloaded {
        seq,
        frames: 77,
        lateness: 0.183,
        deadline: 0.1,
        command,
    }
}

#[test]
fn answers_round_trip() {
    let mut enc = ReplyEncoder::new();
    let mut with_error_only = full_reply();
    with_error_only.estimate.covariance = None;
    let mut with_cov_only = full_reply();
    with_cov_only.diagnostics.controller_error = None;
    for (seq, r) in [
        (Some(1), full_reply()),
        (None, full_reply()),
        (Some(0), bare_reply()),
        (Some(u64::MAX), partial_reply()),
        (Some(5), with_error_only),
        (Some(6), with_cov_only),
    ] {
        let b = enc.estimate(seq, &r);
        let extra = r.estimate.covariance.map_or(0, |_| COVARIANCE_LEN)
            + r.diagnostics
                .controller_error
                .as_ref()
                .map_or(0, |m| 4 + m.len());
        assert_eq!(b.len(), ESTIMATE_LEN + extra);
        assert_eq!(decode_reply(&b).unwrap(), Reply::Estimate(seq, r.clone()));
    }
    for (seq, c) in [
        (Some(3), full_reply().command),
        (None, bare_reply().command),
    ] {
        let o = overloaded(seq, c);
        let b = enc.overloaded(&o);
        assert_eq!(b.len(), OVERLOADED_LEN);
        assert_eq!(decode_reply(&b).unwrap(), Reply::Overloaded(o));
    }
}

#[test]
fn a_reply_of_a_real_step_round_trips_bit_for_bit() {
    use crate::session::{Session, SessionSpec};
    let spec: SessionSpec = crate::api::dto::CreateSession::default().resolve().unwrap();
    let s = Session::new(crate::ids::SessionId::random(), spec).unwrap();
    let m = crate::metrics::Metrics::new().unwrap();
    let mut enc = ReplyEncoder::new();
    for k in 0u32..40 {
        let t = f64::from(k) / 30.0;
        let f = FrameDto {
            t,
            x: Some(3.645e-3 + (t * 37.0).sin() * 2e-6),
            y: (k % 7 != 3).then_some(3.645e-3 + (t * 53.0).cos() * 2e-6),
            vx: None,
            vy: None,
            applied: None,
        };
        let b = encode_frame(Some(u64::from(k)), &f).unwrap();
        let (seq, input) = server_reads(&b).unwrap();
        let (out, _) = s.step(&input, &m).unwrap();
        for cov in [false, true] {
            let reply = EstimateReply::new(&out, cov);
            let bytes = enc.estimate(seq, &reply);
            let Reply::Estimate(got_seq, got) = decode_reply(&bytes).unwrap() else {
                panic!()
            };
            assert_eq!(got_seq, Some(u64::from(k)));
            // The JSON answer, bit for bit (JSON numbers are written shortest round-trip).
            let json = |r: &EstimateReply| {
                serde_json::to_string(&WsEstimate {
                    seq,
                    reply: r.clone(),
                })
                .unwrap()
            };
            assert_eq!(json(&got), json(&reply));
        }
    }
}

#[test]
fn codes_decode_to_what_they_encode() {
    for (i, v) in SOURCES.iter().enumerate() {
        assert_eq!(usize::from(source_code(*v)), i);
    }
    for (i, v) in SIGNS.iter().enumerate() {
        assert_eq!(usize::from(sign_code(*v)), i);
    }
    for (i, v) in GATES.iter().enumerate() {
        assert_eq!(usize::from(gate_code(*v)), i);
    }
    for (i, v) in OUTCOMES.iter().enumerate() {
        assert_eq!(usize::from(outcome_code(*v)), i);
    }
    for (i, v) in GAINS.iter().enumerate() {
        assert_eq!(usize::from(gain_code(*v)), i);
    }
    for (i, v) in APPLIED_SOURCES.iter().enumerate() {
        assert_eq!(usize::from(applied_source_code(*v)), i);
    }
    for (i, v) in HEALTHS.iter().enumerate() {
        assert_eq!(usize::from(health_code(*v)), i);
    }
    for (i, v) in RESETS.iter().enumerate() {
        assert_eq!(usize::from(reset_code(Some(*v))), i + 1);
    }
}

#[test]
fn malformed_answers_are_refused() {
    let mut enc = ReplyEncoder::new();
    let full = enc.estimate(Some(1), &full_reply()).to_vec();
    let bare = enc.estimate(Some(1), &bare_reply()).to_vec();
    let over = enc
        .overloaded(&overloaded(Some(1), bare_reply().command))
        .to_vec();
    let err = |b: &[u8]| decode_reply(b).unwrap_err().field;
    for b in [&full, &bare, &over] {
        for len in [0, 1, 16, b.len() - 1] {
            assert_eq!(err(&b[..len]), "body", "{len} bytes");
        }
        let mut long = b.clone();
        long.push(0);
        assert_eq!(err(&long), "body");
        let mut m = b.clone();
        m[0] = 0x80;
        assert_eq!(err(&m), "type");
        m = b.clone();
        m[1] |= 1 << 6;
        assert_eq!(err(&m), "flags");
        m = b.clone();
        m[3] = 1;
        assert_eq!(err(&m), "reserved");
    }
    let mut m = bare.clone();
    m[ESTIMATE_COMMAND_AT] = 5;
    assert_eq!(err(&m), "command.source");
    m = bare.clone();
    m[301] = 6;
    assert_eq!(err(&m), "diagnostics.gain");
    m = bare.clone();
    m[306] = 3;
    assert_eq!(err(&m), "diagnostics.reset");
    m = bare.clone();
    m[136] = 2;
    assert_eq!(err(&m), "estimate.heading_observable");
    m = bare.clone();
    m[137] = 0b10;
    assert_eq!(err(&m), "estimate.calibration");
    m = full.clone();
    let at = ESTIMATE_LEN + COVARIANCE_LEN + 4;
    m[at] = 0xff;
    assert_eq!(err(&m), "diagnostics.controller_error");
}

#[test]
fn the_encoder_reuses_its_buffer_once_the_answers_are_dropped() {
    let mut enc = ReplyEncoder::new();
    let r = partial_reply();
    let first = enc.estimate(Some(1), &r);
    let base = first.as_ptr() as usize;
    drop(first);
    // Answers follow each other in the buffer; past its end, the buffer is taken again.
    let mut wrapped = 0;
    let mut last = base;
    for seq in 2..200 {
        let b = enc.estimate(Some(seq), &r);
        let at = b.as_ptr() as usize;
        assert!(
            at >= base && at + b.len() <= base + ReplyEncoder::ARENA,
            "answer {seq} is outside the first buffer"
        );
        wrapped += usize::from(at < last);
        last = at;
    }
    assert!(wrapped >= 4, "{wrapped}");
    // Answers still held (queued for the socket) are never overwritten.
    let held: Vec<Bytes> = (0..100).map(|s| enc.estimate(Some(s), &r)).collect();
    for (s, b) in held.iter().enumerate() {
        assert_eq!(
            decode_reply(b).unwrap(),
            Reply::Estimate(Some(s as u64), r.clone())
        );
    }
}

// ---------------------------------------------------------------------------------------
// The layout tables of docs/api.md against the bytes.
// ---------------------------------------------------------------------------------------

/// One row of a layout table: `| a..b | type | member | notes |`.
#[derive(Debug)]
struct Row {
    from: usize,
    to: usize,
    ty: String,
    members: Vec<String>,
    notes: String,
}

/// The rows of the table after `<!-- binary-layout: NAME -->` (rows whose bytes are not a
/// range, such as the variable tail, are left out).
fn table(name: &str) -> Vec<Row> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/api.md");
    let doc = std::fs::read_to_string(path).unwrap();
    let marker = format!("<!-- binary-layout: {name} -->");
    let at = doc
        .find(&marker)
        .unwrap_or_else(|| panic!("{marker} not in docs/api.md"));
    doc[at + marker.len()..]
        .lines()
        .skip(1)
        .take_while(|l| l.starts_with('|'))
        .skip(2)
        .filter_map(|l| {
            let cells: Vec<&str> = l.trim_matches('|').split('|').map(str::trim).collect();
            let (from, to) = cells[0].split_once("..")?;
            Some(Row {
                from: from.parse().ok()?,
                to: to.parse().ok()?,
                ty: cells[1].to_string(),
                members: cells[2]
                    .split(" / ")
                    .map(|m| m.trim_matches('`').to_string())
                    .collect(),
                notes: cells[3].to_string(),
            })
        })
        .collect()
}

/// The JSON member at a dotted path (`Value::Null` when absent).
fn at_path<'a>(v: &'a Value, path: &str) -> &'a Value {
    path.split('.').fold(v, |v, k| &v[k])
}

/// Set when the JSON member is present and neither null nor false.
fn truthy(v: &Value) -> bool {
    !matches!(v, Value::Null | Value::Bool(false))
}

/// Backticked words of a note.
fn quoted(notes: &str) -> Vec<&str> {
    notes.split('`').skip(1).step_by(2).collect()
}

/// Checks every row of table `name` against `bytes` (from `base`) and the JSON form of the
/// same message; `absent` is what an absent f64 is written as. Returns where the table ends.
fn check_table(name: &str, bytes: &[u8], base: usize, json: &Value, absent: f64) -> usize {
    let rows = table(name);
    assert!(!rows.is_empty(), "table {name}");
    let mut end = 0;
    for row in &rows {
        let what = format!("{name} {}..{} {:?}", row.from, row.to, row.members);
        let member = &row.members[0];
        let value = row
            .members
            .iter()
            .map(|m| at_path(json, m))
            .find(|v| !v.is_null())
            .unwrap_or(&Value::Null);
        let Some(b) = bytes.get(base + row.from..base + row.to) else {
            // Only the optional tail may be missing, and only when the member is.
            assert!(row.ty == "f64 × 36" && value.is_null(), "{what}: missing");
            continue;
        };
        match row.ty.as_str() {
            "u8" if member == "type" => {
                let hex = quoted(&row.notes)[0].trim_start_matches("0x");
                assert_eq!(b, [u8::from_str_radix(hex, 16).unwrap()], "{what}");
            }
            "u8" if member == "applied" => {} // the frame's kind: tested by the round trips
            "u8" => assert_eq!(u64::from(b[0]), value.as_u64().unwrap(), "{what}"),
            "u32" => {
                let got = u32::from_le_bytes(b.try_into().unwrap());
                assert_eq!(u64::from(got), value.as_u64().unwrap_or(0), "{what}");
            }
            "u64" => {
                let got = u64::from_le_bytes(b.try_into().unwrap());
                assert_eq!(got, value.as_u64().unwrap_or(0), "{what}");
            }
            "f64" => {
                let got = f64::from_le_bytes(b.try_into().unwrap());
                let want = value.as_f64().unwrap_or(absent);
                assert_eq!(got.to_bits(), want.to_bits(), "{what}: {got} vs {want}");
            }
            "bool" => assert_eq!(b, [u8::from(value.as_bool().unwrap())], "{what}"),
            "zero" => assert!(b.iter().all(|&x| x == 0), "{what}"),
            "code" => {
                // "0 `absent`, 1 `accepted`, …" ("0 null": the member is null).
                let codes: Vec<(u8, Option<&str>)> = row
                    .notes
                    .split(", ")
                    .map(|c| {
                        let (n, name) = c.split_once(' ').unwrap();
                        (
                            n.parse().unwrap(),
                            (name != "null").then(|| name.trim_matches('`')),
                        )
                    })
                    .collect();
                let want = codes
                    .iter()
                    .find(|(_, name)| *name == value.as_str())
                    .unwrap_or_else(|| panic!("{what}: {value} not among {codes:?}"))
                    .0;
                assert_eq!(b[0], want, "{what}");
            }
            "bits" => {
                let mut expected = 0u8;
                for part in row.notes.split(", ") {
                    let Some(rest) = part.strip_prefix('b') else {
                        continue;
                    };
                    let (k, path) = rest.split_once(' ').unwrap();
                    let path = quoted(path)[0];
                    if truthy(at_path(json, path)) {
                        expected |= 1 << k.parse::<u8>().unwrap();
                    }
                }
                assert_eq!(b[0], expected, "{what}");
            }
            "command" => {
                let inner = check_table("command", bytes, base + row.from, json, absent);
                assert_eq!(inner, row.to - row.from, "{what}");
            }
            "f64 × 36" => {
                let rows = value.as_array().unwrap();
                let want: Vec<f64> = rows
                    .iter()
                    .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
                    .collect();
                let got: Vec<f64> = b
                    .chunks(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect();
                assert_eq!(got, want, "{what}");
                continue;
            }
            other => panic!("{what}: unknown type {other}"),
        }
        assert_eq!(row.from, end, "{what}: the rows must be contiguous");
        end = row.to;
    }
    end
}

#[test]
fn the_documented_frame_layout_is_the_encoders() {
    let mut amps = frame(2.0);
    amps.applied = amplitudes(1e-6, 2e-6, 3e-6);
    let bare = FrameDto {
        t: 3.0,
        x: None,
        y: None,
        vx: None,
        vy: None,
        applied: None,
    };
    for (seq, f) in [(Some(42), frame(1.0)), (None, amps), (Some(1), bare)] {
        let b = encode_frame(seq, &f).unwrap();
        let mut json = serde_json::to_value(f).unwrap();
        json["seq"] = json!(seq);
        assert_eq!(check_table("frame", &b, 0, &json, 0.0), FRAME_LEN);
    }
}

#[test]
fn the_documented_answer_layouts_are_the_encoders() {
    let mut enc = ReplyEncoder::new();
    for (seq, r) in [
        (Some(42), full_reply()),
        (None, bare_reply()),
        (Some(7), partial_reply()),
    ] {
        let b = enc.estimate(seq, &r);
        let json = serde_json::to_value(WsEstimate { seq, reply: r }).unwrap();
        assert_eq!(
            check_table("estimate", &b, 0, &json, f64::NAN),
            ESTIMATE_LEN
        );
        let o = overloaded(seq, full_reply().command);
        let b = enc.overloaded(&o);
        let json = serde_json::to_value(&o).unwrap();
        assert_eq!(
            check_table("overloaded", &b, 0, &json, f64::NAN),
            OVERLOADED_LEN
        );
    }
}

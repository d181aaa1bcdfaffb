//! The binary encoding of the stream, negotiated with `Sec-WebSocket-Protocol:
//! microswim.bin.v3` ([`SUBPROTOCOL`]): fixed little-endian layouts of a frame (client →
//! server, [`FRAME_LEN`] bytes) and of the two answers to it, `estimate`
//! ([`ESTIMATE_LEN`] bytes, then the covariance and the controller's error when present) and
//! `overloaded` ([`OVERLOADED_LEN`] bytes). Every other message of a binary session is the
//! JSON text message of [`super::ws`]. The byte offsets are tabled in docs/api.md (section
//! "Binary frames"); the tests of this module read that table and check every number field
//! of it against the bytes this module writes.
//!
//! A binary frame decodes into the JSON path's [`FrameDto`], which is then validated by
//! [`FrameDto::validate`] like a JSON frame: this module checks only the layout (length,
//! message type, flags, that reserved and absent slots are zero), never a value, so a NaN
//! or a negative amplitude is refused by the same rule, with the same problem, as over JSON.
//! The answers are written from the JSON path's [`EstimateReply`] and [`WsOverloaded`], so
//! they carry exactly what the JSON answers carry (`diagnostics.gated` is implied by
//! `diagnostics.channels`; a `null` of the JSON answer is a NaN here).
//!
//! [`ReplyEncoder`] writes the answers into one buffer that it reuses once the socket has
//! written them: in steady state an answer costs no allocation.

use bytes::{BufMut, Bytes, BytesMut};

use super::frame::{AmplitudesDto, AppliedDto, FrameDto};
use super::reply::{
    AppliedOutDto, AppliedSourceDto, CareDto, ChannelOutcomeDto, ChannelsDto, CommandDto,
    CommandSourceDto, DiagnosticsDto, EstimateDto, EstimateReply, FrequenciesDto, GainDto,
    GatedDto, HealthDto, ImplausibleDto, InnovationDto, NisWindowDto, ResetReasonDto,
    SaturationDto, StaleDto, StdDto, TorqueGateDto, TorqueSignDto, TrackingDto,
};
use super::ws::WsOverloaded;
use crate::api::problem::{ApiError, ProblemType};
use crate::estimate::{CalibrationEstimate, GainEstimate};

/// The WebSocket subprotocol that selects this encoding.
pub const SUBPROTOCOL: &str = "microswim.bin.v3";

/// Message types (byte 0 of every binary message).
pub mod kind {
    /// A frame (client → server).
    pub const FRAME: u8 = 0x01;
    /// The `estimate` answering a frame.
    pub const ESTIMATE: u8 = 0x81;
    /// The `overloaded` answer to a frame read too late (not stepped).
    pub const OVERLOADED: u8 = 0x82;
}

/// Bits of a frame's `flags` (byte 1): which optional members it carries.
pub mod frame_flag {
    /// `seq` (bytes 8..16).
    pub const SEQ: u8 = 1 << 0;
    /// `x` (bytes 24..32).
    pub const X: u8 = 1 << 1;
    /// `y` (bytes 32..40).
    pub const Y: u8 = 1 << 2;
    /// `vx` (bytes 40..48).
    pub const VX: u8 = 1 << 3;
    /// `vy` (bytes 48..56).
    pub const VY: u8 = 1 << 4;
    /// Every defined bit.
    pub const ALL: u8 = SEQ | X | Y | VX | VY;
}

/// A frame's `applied` (byte 2): what bytes 56..80 hold.
pub mod applied_kind {
    /// No `applied`: the session's last issued command is assumed (bytes 56..80 zero).
    pub const NONE: u8 = 0;
    /// `applied.force`, `applied.torque` (bytes 56..72; 72..80 zero).
    pub const FORCE: u8 = 1;
    /// `applied.amplitudes.fwd`, `.ccw`, `.cw` (bytes 56..80).
    pub const AMPLITUDES: u8 = 2;
}

/// Bits of an answer's `flags` (byte 1).
pub mod reply_flag {
    /// `seq` (bytes 8..16) is the frame's; clear: the frame had none (the bytes are zero).
    pub const SEQ: u8 = 1 << 0;
    /// The 6×6 covariance follows the fixed part (`estimate` with `?covariance=true`).
    pub const COVARIANCE: u8 = 1 << 1;
    /// `diagnostics.controller_error` follows (after the covariance, if any).
    pub const CONTROLLER_ERROR: u8 = 1 << 2;
}

/// Length of a frame.
pub const FRAME_LEN: usize = 80;
/// Length of an `estimate` without its optional tail.
pub const ESTIMATE_LEN: usize = 464;
/// Length of the covariance block (36 f64, row-major, state order x, vx, y, vy, φ, ω).
pub const COVARIANCE_LEN: usize = 288;
/// Length of an `overloaded` answer.
pub const OVERLOADED_LEN: usize = 128;
/// Length of the command block (in both answers).
const COMMAND_LEN: usize = 88;
/// Where the command block starts in an `estimate`.
const ESTIMATE_COMMAND_AT: usize = 208;
/// Where the command block starts in an `overloaded`.
const OVERLOADED_COMMAND_AT: usize = 40;

/// A layout error of a binary message: the field (or `body`) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{field}`: {message}")]
pub struct WireError {
    /// The field the error is about, as the JSON path names it (`x`, `applied.torque`), a
    /// member of the layout (`type`, `flags`, `reserved`), or `body` for the whole message.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}

impl WireError {
    fn new(field: &'static str, message: impl Into<String>) -> Self {
        WireError {
            field,
            message: message.into(),
        }
    }
}

impl From<WireError> for ApiError {
    fn from(e: WireError) -> Self {
        ApiError::new(ProblemType::InvalidField, e.message, e.field)
    }
}

// ---------------------------------------------------------------------------------------
// Frames (client → server)
// ---------------------------------------------------------------------------------------

/// The name of the frame member that holds byte `at` (`applied`: byte 2, the kind, when it
/// is known).
fn frame_field(at: usize, applied: Option<u8>) -> &'static str {
    const NAMES: [&str; 10] = [
        "type", "flags", "applied", "reserved", "seq", "t", "x", "y", "vx", "vy",
    ];
    const STARTS: [usize; 10] = [0, 1, 2, 3, 8, 16, 24, 32, 40, 48];
    if at >= 56 {
        let slot = ((at - 56) / 8).min(2);
        return applied_slot(applied, slot);
    }
    let i = STARTS.partition_point(|&s| s <= at) - 1;
    NAMES[i]
}

/// The name of slot `i` (0..3, bytes 56 + 8i) of `applied`.
fn applied_slot(applied: Option<u8>, i: usize) -> &'static str {
    match (applied, i) {
        (Some(applied_kind::FORCE), 0) => "applied.force",
        (Some(applied_kind::FORCE), 1) => "applied.torque",
        (Some(applied_kind::AMPLITUDES), 0) => "applied.amplitudes.fwd",
        (Some(applied_kind::AMPLITUDES), 1) => "applied.amplitudes.ccw",
        (Some(applied_kind::AMPLITUDES), _) => "applied.amplitudes.cw",
        _ => "applied",
    }
}

fn le8(b: &[u8], at: usize) -> [u8; 8] {
    let mut a = [0; 8];
    a.copy_from_slice(&b[at..at + 8]);
    a
}

/// The `seq` of a binary frame whose layout may be wrong (to echo it in the error), if its
/// bytes are there and its flag is set.
pub fn frame_seq(b: &[u8]) -> Option<u64> {
    (b.len() >= 16 && b[0] == kind::FRAME && b[1] & frame_flag::SEQ != 0)
        .then(|| u64::from_le_bytes(le8(b, 8)))
}

/// Reads a binary frame into the JSON path's form: its `seq` and the frame, not yet
/// validated (that is [`FrameDto::validate`]'s, as for a JSON frame). Refuses a wrong
/// length, type, flag or `applied` kind, and nonzero bytes in a reserved slot or in the slot
/// of a member the flags say is absent, naming the field.
pub fn decode_frame(b: &[u8]) -> Result<(Option<u64>, FrameDto), WireError> {
    let applied = b.get(2).copied();
    if b.len() < FRAME_LEN {
        let field = frame_field(b.len(), applied);
        return Err(WireError::new(
            field,
            format!(
                "binary frame truncated: {} of {FRAME_LEN} bytes, `{field}` (from byte {}) is missing",
                b.len(),
                b.len()
            ),
        ));
    }
    if b.len() > FRAME_LEN {
        return Err(WireError::new(
            "body",
            format!(
                "a binary frame ({SUBPROTOCOL}) has exactly {FRAME_LEN} bytes; this message has {}",
                b.len()
            ),
        ));
    }
    if b[0] != kind::FRAME {
        return Err(WireError::new(
            "type",
            format!(
                "unknown binary message type 0x{:02x} (a client sends 0x{:02x}, a frame; other messages are JSON text)",
                b[0],
                kind::FRAME
            ),
        ));
    }
    let flags = b[1];
    if flags & !frame_flag::ALL != 0 {
        return Err(WireError::new(
            "flags",
            format!("undefined flag bits 0x{:02x}", flags & !frame_flag::ALL),
        ));
    }
    let Some(applied) = applied.filter(|a| *a <= applied_kind::AMPLITUDES) else {
        return Err(WireError::new(
            "applied",
            format!(
                "`applied` kind {} is not 0 (none), 1 (force, torque) or 2 (amplitudes)",
                b[2]
            ),
        ));
    };
    if b[3..8].iter().any(|&x| x != 0) {
        return Err(WireError::new(
            "reserved",
            "bytes 3..8 are reserved and must be zero",
        ));
    }
    let zero = |at: usize| le8(b, at) == [0; 8];
    let absent = |field: &'static str, at: usize, why: &str| {
        WireError::new(
            field,
            format!(
                "`{field}` is absent ({why}) but bytes {at}..{} are not zero",
                at + 8
            ),
        )
    };
    let f64_at = |at: usize| f64::from_le_bytes(le8(b, at));
    let member = |flag: u8, field: &'static str, at: usize| {
        if flags & flag != 0 {
            Ok(Some(f64_at(at)))
        } else if zero(at) {
            Ok(None)
        } else {
            Err(absent(field, at, "its flag is clear"))
        }
    };
    let seq = if flags & frame_flag::SEQ != 0 {
        Some(u64::from_le_bytes(le8(b, 8)))
    } else if zero(8) {
        None
    } else {
        return Err(absent("seq", 8, "its flag is clear"));
    };
    let unused = |from: usize| {
        (from..3).try_for_each(|i| {
            let at = 56 + 8 * i;
            if zero(at) {
                Ok(())
            } else {
                Err(absent(
                    "applied",
                    at,
                    "not used by `applied` kind of byte 2",
                ))
            }
        })
    };
    let applied = match applied {
        applied_kind::FORCE => {
            unused(2)?;
            Some(AppliedDto {
                force: Some(f64_at(56)),
                torque: Some(f64_at(64)),
                amplitudes: None,
            })
        }
        applied_kind::AMPLITUDES => Some(AppliedDto {
            force: None,
            torque: None,
            amplitudes: Some(AmplitudesDto {
                fwd: f64_at(56),
                ccw: f64_at(64),
                cw: f64_at(72),
            }),
        }),
        _ => {
            unused(0)?;
            None
        }
    };
    let frame = FrameDto {
        t: f64_at(16),
        x: member(frame_flag::X, "x", 24)?,
        y: member(frame_flag::Y, "y", 32)?,
        vx: member(frame_flag::VX, "vx", 40)?,
        vy: member(frame_flag::VY, "vy", 48)?,
        applied,
    };
    Ok((seq, frame))
}

/// Writes a frame (the client's side). Values are written as they are (a NaN too: the
/// server refuses it as it refuses a non-finite JSON number); `applied` must be `force` with
/// `torque`, or `amplitudes`, the shapes the layout holds.
pub fn encode_frame(seq: Option<u64>, f: &FrameDto) -> Result<[u8; FRAME_LEN], WireError> {
    let mut b = [0u8; FRAME_LEN];
    b[0] = kind::FRAME;
    let mut flags = 0;
    if let Some(s) = seq {
        flags |= frame_flag::SEQ;
        b[8..16].copy_from_slice(&s.to_le_bytes());
    }
    b[16..24].copy_from_slice(&f.t.to_le_bytes());
    for (flag, at, v) in [
        (frame_flag::X, 24, f.x),
        (frame_flag::Y, 32, f.y),
        (frame_flag::VX, 40, f.vx),
        (frame_flag::VY, 48, f.vy),
    ] {
        if let Some(v) = v {
            flags |= flag;
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
        }
    }
    b[1] = flags;
    let slots = match f.applied {
        None => None,
        Some(AppliedDto {
            force: Some(force),
            torque: Some(torque),
            amplitudes: None,
        }) => Some((applied_kind::FORCE, [force, torque, 0.0])),
        Some(AppliedDto {
            force: None,
            torque: None,
            amplitudes: Some(a),
        }) => Some((applied_kind::AMPLITUDES, [a.fwd, a.ccw, a.cw])),
        Some(_) => {
            return Err(WireError::new(
                "applied",
                "a binary frame carries `force` with `torque`, or `amplitudes`",
            ));
        }
    };
    if let Some((k, values)) = slots {
        b[2] = k;
        for (i, v) in values.into_iter().enumerate() {
            b[56 + 8 * i..64 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
    }
    Ok(b)
}

// ---------------------------------------------------------------------------------------
// Codes of the answers' enumerations: encoded by exhaustive matches (a new variant does not
// compile without a code), decoded by position in these tables (tested to agree).
// ---------------------------------------------------------------------------------------

const SOURCES: [CommandSourceDto; 5] = [
    CommandSourceDto::None,
    CommandSourceDto::Controller,
    CommandSourceDto::ControllerFailed,
    CommandSourceDto::Unhealthy,
    CommandSourceDto::Watchdog,
];
const SIGNS: [TorqueSignDto; 2] = [TorqueSignDto::Ccw, TorqueSignDto::Cw];
const GATES: [TorqueGateDto; 3] = [
    TorqueGateDto::Active,
    TorqueGateDto::Deadband,
    TorqueGateDto::Hysteresis,
];
const OUTCOMES: [ChannelOutcomeDto; 4] = [
    ChannelOutcomeDto::Absent,
    ChannelOutcomeDto::Accepted,
    ChannelOutcomeDto::Gated,
    ChannelOutcomeDto::Reacquired,
];
const GAINS: [GainDto; 6] = [
    GainDto::UpdateOnly,
    GainDto::EkfJacobian,
    GainDto::SdcPropagated,
    GainDto::SdcCare,
    GainDto::SdcCareFallback,
    GainDto::Unscented,
];
const APPLIED_SOURCES: [AppliedSourceDto; 2] =
    [AppliedSourceDto::Frame, AppliedSourceDto::LastCommand];
const HEALTHS: [HealthDto; 4] = [
    HealthDto::Ok,
    HealthDto::Degraded,
    HealthDto::Lost,
    HealthDto::Diverged,
];
/// Code 0 is "no reset"; a reason's code is its position here plus one.
const RESETS: [ResetReasonDto; 2] = [ResetReasonDto::Numerical, ResetReasonDto::NisExplosion];

fn source_code(s: CommandSourceDto) -> u8 {
    match s {
        CommandSourceDto::None => 0,
        CommandSourceDto::Controller => 1,
        CommandSourceDto::ControllerFailed => 2,
        CommandSourceDto::Unhealthy => 3,
        CommandSourceDto::Watchdog => 4,
    }
}

fn sign_code(s: TorqueSignDto) -> u8 {
    match s {
        TorqueSignDto::Ccw => 0,
        TorqueSignDto::Cw => 1,
    }
}

fn gate_code(g: TorqueGateDto) -> u8 {
    match g {
        TorqueGateDto::Active => 0,
        TorqueGateDto::Deadband => 1,
        TorqueGateDto::Hysteresis => 2,
    }
}

fn outcome_code(c: ChannelOutcomeDto) -> u8 {
    match c {
        ChannelOutcomeDto::Absent => 0,
        ChannelOutcomeDto::Accepted => 1,
        ChannelOutcomeDto::Gated => 2,
        ChannelOutcomeDto::Reacquired => 3,
    }
}

fn gain_code(g: GainDto) -> u8 {
    match g {
        GainDto::UpdateOnly => 0,
        GainDto::EkfJacobian => 1,
        GainDto::SdcPropagated => 2,
        GainDto::SdcCare => 3,
        GainDto::SdcCareFallback => 4,
        GainDto::Unscented => 5,
    }
}

fn applied_source_code(s: AppliedSourceDto) -> u8 {
    match s {
        AppliedSourceDto::Frame => 0,
        AppliedSourceDto::LastCommand => 1,
    }
}

fn health_code(h: HealthDto) -> u8 {
    match h {
        HealthDto::Ok => 0,
        HealthDto::Degraded => 1,
        HealthDto::Lost => 2,
        HealthDto::Diverged => 3,
    }
}

fn reset_code(r: Option<ResetReasonDto>) -> u8 {
    match r {
        None => 0,
        Some(ResetReasonDto::Numerical) => 1,
        Some(ResetReasonDto::NisExplosion) => 2,
    }
}

/// Bits from booleans, the first the lowest.
fn bits<const N: usize>(flags: [bool; N]) -> u8 {
    flags
        .iter()
        .enumerate()
        .fold(0, |acc, (i, &f)| acc | (u8::from(f) << i))
}

// ---------------------------------------------------------------------------------------
// Answers (server → client)
// ---------------------------------------------------------------------------------------

/// Writes the binary answers of one connection into a buffer it reuses: the bytes of an
/// answer are a slice of it, and once the socket has written (dropped) them the space is
/// taken again, so that an answer allocates nothing in steady state (one allocation of
/// [`ReplyEncoder::ARENA`] bytes per that many bytes of answers still queued).
#[derive(Debug, Default)]
pub struct ReplyEncoder {
    buf: BytesMut,
}

impl ReplyEncoder {
    /// The buffer's size: room for 38 `estimate` answers.
    pub const ARENA: usize = 16 * 1024;

    /// An encoder with no buffer yet (the first answer allocates it).
    pub fn new() -> Self {
        Self::default()
    }

    fn room(&mut self, n: usize) -> &mut BytesMut {
        if self.buf.capacity() < n {
            // Reclaims the whole buffer when every earlier answer was dropped; else a new one.
            self.buf.reserve(n.max(Self::ARENA));
        }
        &mut self.buf
    }

    /// The `estimate` answering the frame `seq`.
    pub fn estimate(&mut self, seq: Option<u64>, r: &EstimateReply) -> Bytes {
        let e = &r.estimate;
        let d = &r.diagnostics;
        let error = d.controller_error.as_deref().map(str::as_bytes);
        let len = ESTIMATE_LEN
            + e.covariance.map_or(0, |_| COVARIANCE_LEN)
            + error.map_or(0, |m| 4 + m.len());
        let b = self.room(len);
        b.put_u8(kind::ESTIMATE);
        b.put_u8(bits([
            seq.is_some(),
            e.covariance.is_some(),
            error.is_some(),
        ]));
        b.put_bytes(0, 6);
        b.put_u64_le(seq.unwrap_or(0));
        b.put_u64_le(r.frame);
        b.put_f64_le(r.t);
        for v in [e.x, e.y, e.phi, e.phi_unwrapped, e.vx, e.vy, e.omega] {
            b.put_f64_le(v);
        }
        let s = &e.std;
        for v in [s.x, s.y, s.phi, s.vx, s.vy, s.omega] {
            b.put_f64_le(v);
        }
        // 136
        b.put_u8(u8::from(e.heading_observable));
        let gains = e
            .calibration
            .map_or([None; 4], |c| [c.thrust, c.torque, c.drag, c.friction]);
        b.put_u8(bits([
            e.calibration.is_some(),
            gains[0].is_some(),
            gains[1].is_some(),
            gains[2].is_some(),
            gains[3].is_some(),
        ]));
        b.put_bytes(0, 6);
        // 144
        for g in gains {
            let (value, sigma) = g.map_or((f64::NAN, f64::NAN), |g| (g.value, g.sigma));
            b.put_f64_le(value);
            b.put_f64_le(sigma);
        }
        debug_assert_eq!(b.len(), ESTIMATE_COMMAND_AT);
        put_command(b, &r.command);
        debug_assert_eq!(b.len(), ESTIMATE_COMMAND_AT + COMMAND_LEN);
        b.put_u8(d.nis_dof);
        let c = &d.channels;
        for o in [c.x, c.y, c.vx, c.vy] {
            b.put_u8(outcome_code(o));
        }
        b.put_u8(gain_code(d.gain));
        b.put_u8(bits([d.care.is_some(), d.care.is_some_and(|c| c.warm)]));
        b.put_u8(u8::from(d.care_fallback));
        b.put_u8(applied_source_code(d.applied.source));
        b.put_u8(health_code(d.health));
        b.put_u8(reset_code(d.reset));
        b.put_u8(u8::from(d.revised));
        b.put_u8(u8::from(d.nis_window.consistent));
        b.put_u8(bits([d.stale.x, d.stale.y]));
        b.put_u8(bits([
            d.implausible.x,
            d.implausible.y,
            d.implausible.velocity,
        ]));
        b.put_u8(0);
        // 312
        b.put_u32_le(d.care.map_or(0, |c| c.iterations));
        b.put_u32_le(d.nis_window.dof);
        b.put_u64_le(d.care_fallbacks);
        let opt = |v: Option<f64>| v.unwrap_or(f64::NAN);
        let ni = &d.normalized_innovation;
        for v in [
            d.nis,
            opt(ni.x),
            opt(ni.y),
            opt(ni.vx),
            opt(ni.vy),
            opt(d.care.map(|c| c.residual)),
            d.noise_scale,
            d.applied.force,
            d.applied.torque,
            d.nis_window.mean,
            d.nis_window.lower,
            opt(d.nis_window.upper),
            d.fading,
        ] {
            b.put_f64_le(v);
        }
        // 432
        for g in gains {
            b.put_f64_le(g.map_or(f64::NAN, |g| g.nominal_weight));
        }
        debug_assert_eq!(b.len(), ESTIMATE_LEN);
        if let Some(p) = &e.covariance {
            for v in p.iter().flatten() {
                b.put_f64_le(*v);
            }
        }
        if let Some(m) = error {
            // A message is far below 4 GiB; the length is the bytes that follow.
            let n = u32::try_from(m.len()).unwrap_or(u32::MAX);
            b.put_u32_le(n);
            b.put_slice(&m[..n as usize]);
        }
        debug_assert_eq!(b.len(), len);
        self.buf.split().freeze()
    }

    /// The `overloaded` answer.
    pub fn overloaded(&mut self, o: &WsOverloaded) -> Bytes {
        let b = self.room(OVERLOADED_LEN);
        b.put_u8(kind::OVERLOADED);
        b.put_u8(bits([o.seq.is_some()]));
        b.put_bytes(0, 6);
        b.put_u64_le(o.seq.unwrap_or(0));
        b.put_u64_le(o.frames);
        b.put_f64_le(o.lateness);
        b.put_f64_le(o.deadline);
        debug_assert_eq!(b.len(), OVERLOADED_COMMAND_AT);
        put_command(b, &o.command);
        debug_assert_eq!(b.len(), OVERLOADED_COMMAND_AT + COMMAND_LEN);
        debug_assert_eq!(b.len(), OVERLOADED_LEN);
        self.buf.split().freeze()
    }
}

/// The command block (88 bytes).
fn put_command(b: &mut BytesMut, c: &CommandDto) {
    b.put_u8(source_code(c.source));
    b.put_u8(sign_code(c.sign));
    b.put_u8(gate_code(c.torque_gate));
    let s = &c.saturated;
    b.put_u8(bits([s.thrust_clipped_negative, s.fwd, s.ccw, s.cw]));
    b.put_u8(bits([
        c.tracking.is_some(),
        c.tracking.is_some_and(|t| t.thrust_clipped),
    ]));
    b.put_bytes(0, 3);
    let (pos, heading) = c.tracking.map_or((f64::NAN, f64::NAN), |t| {
        (t.position_error, t.heading_error)
    });
    for v in [
        c.force,
        c.torque,
        c.amplitudes.fwd,
        c.amplitudes.ccw,
        c.amplitudes.cw,
        c.frequencies.fwd,
        c.frequencies.ccw,
        c.frequencies.cw,
        pos,
        heading,
    ] {
        b.put_f64_le(v);
    }
}

/// A binary answer, read back (the client's side).
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // decoded and matched at once, never stored
pub enum Reply {
    /// `estimate`: the frame's `seq` and the reply, as the JSON answer carries it.
    Estimate(Option<u64>, EstimateReply),
    /// `overloaded`.
    Overloaded(WsOverloaded),
}

/// Reads a binary answer (for clients and tests). Refuses a wrong length, an unknown type,
/// flag or code, and nonzero reserved bytes.
pub fn decode_reply(b: &[u8]) -> Result<Reply, WireError> {
    match b.first() {
        Some(&kind::ESTIMATE) => decode_estimate(b).map(|(seq, r)| Reply::Estimate(seq, r)),
        Some(&kind::OVERLOADED) => decode_overloaded(b).map(Reply::Overloaded),
        Some(k) => Err(WireError::new(
            "type",
            format!("unknown binary answer type 0x{k:02x}"),
        )),
        None => Err(WireError::new("body", "empty message")),
    }
}

/// A cursor over a message whose length was checked.
struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn u8(&mut self) -> u8 {
        self.at += 1;
        self.b[self.at - 1]
    }

    fn u32(&mut self) -> u32 {
        let mut a = [0; 4];
        a.copy_from_slice(&self.b[self.at..self.at + 4]);
        self.at += 4;
        u32::from_le_bytes(a)
    }

    fn u64(&mut self) -> u64 {
        self.at += 8;
        u64::from_le_bytes(le8(self.b, self.at - 8))
    }

    fn f64(&mut self) -> f64 {
        f64::from_bits(self.u64())
    }

    /// NaN → `None`.
    fn opt(&mut self) -> Option<f64> {
        let v = self.f64();
        (!v.is_nan()).then_some(v)
    }

    fn zeros(&mut self, n: usize) -> Result<(), WireError> {
        let from = self.at;
        self.at += n;
        if self.b[from..self.at].iter().all(|&x| x == 0) {
            Ok(())
        } else {
            Err(WireError::new(
                "reserved",
                format!("bytes {from}..{} are reserved and must be zero", self.at),
            ))
        }
    }

    fn code<T: Copy>(&mut self, table: &[T], field: &'static str) -> Result<T, WireError> {
        let c = self.u8();
        table
            .get(usize::from(c))
            .copied()
            .ok_or_else(|| WireError::new(field, format!("unknown code {c}")))
    }

    /// A byte of bits, of which only the lowest `n` may be set; they, lowest first.
    fn bits<const N: usize>(&mut self, field: &'static str) -> Result<[bool; N], WireError> {
        let v = self.u8();
        if u32::from(v) >> N != 0 {
            return Err(WireError::new(
                field,
                format!("undefined bits in 0x{v:02x}"),
            ));
        }
        Ok(std::array::from_fn(|i| v & (1 << i) != 0))
    }

    fn boolean(&mut self, field: &'static str) -> Result<bool, WireError> {
        self.bits::<1>(field).map(|[b]| b)
    }
}

/// The answer's `flags` and `seq` (bytes 0..16), with the length checked against `fixed`
/// plus what the flags say follows.
fn header<'a>(
    b: &'a [u8],
    fixed: usize,
    defined: u8,
) -> Result<(Reader<'a>, u8, Option<u64>), WireError> {
    if b.len() < fixed {
        return Err(WireError::new(
            "body",
            format!("truncated: {} of {fixed} bytes", b.len()),
        ));
    }
    let mut r = Reader { b, at: 1 };
    let flags = r.u8();
    if flags & !defined != 0 {
        return Err(WireError::new(
            "flags",
            format!("undefined flag bits 0x{:02x}", flags & !defined),
        ));
    }
    r.zeros(6)?;
    let seq = r.u64();
    let seq = (flags & reply_flag::SEQ != 0).then_some(seq);
    Ok((r, flags, seq))
}

fn decode_command(r: &mut Reader<'_>) -> Result<CommandDto, WireError> {
    let source = r.code(&SOURCES, "command.source")?;
    let sign = r.code(&SIGNS, "command.sign")?;
    let torque_gate = r.code(&GATES, "command.torque_gate")?;
    let [thrust_clipped_negative, fwd, ccw, cw] = r.bits("command.saturated")?;
    let [tracked, thrust_clipped] = r.bits("command.tracking")?;
    r.zeros(3)?;
    let [
        force,
        torque,
        a_fwd,
        a_ccw,
        a_cw,
        f_fwd,
        f_ccw,
        f_cw,
        position_error,
        heading_error,
    ] = std::array::from_fn(|_| r.f64());
    Ok(CommandDto {
        source,
        force,
        torque,
        sign,
        torque_gate,
        amplitudes: AmplitudesDto {
            fwd: a_fwd,
            ccw: a_ccw,
            cw: a_cw,
        },
        frequencies: FrequenciesDto {
            fwd: f_fwd,
            ccw: f_ccw,
            cw: f_cw,
        },
        saturated: SaturationDto {
            thrust_clipped_negative,
            fwd,
            ccw,
            cw,
        },
        tracking: tracked.then_some(TrackingDto {
            reference: None,
            position_error,
            heading_error,
            thrust_clipped,
        }),
    })
}

fn decode_estimate(b: &[u8]) -> Result<(Option<u64>, EstimateReply), WireError> {
    let defined = reply_flag::SEQ | reply_flag::COVARIANCE | reply_flag::CONTROLLER_ERROR;
    let (mut r, flags, seq) = header(b, ESTIMATE_LEN, defined)?;
    let covariance = flags & reply_flag::COVARIANCE != 0;
    let with_error = flags & reply_flag::CONTROLLER_ERROR != 0;
    let error_at = ESTIMATE_LEN + if covariance { COVARIANCE_LEN } else { 0 };
    let error_len = if with_error {
        let Some(n) = b.get(error_at..error_at + 4) else {
            return Err(WireError::new(
                "body",
                format!("truncated: no controller error length at byte {error_at}"),
            ));
        };
        let mut a = [0; 4];
        a.copy_from_slice(n);
        4 + u32::from_le_bytes(a) as usize
    } else {
        0
    };
    if b.len() != error_at + error_len {
        return Err(WireError::new(
            "body",
            format!(
                "an estimate with these flags has {} bytes; this message has {}",
                error_at + error_len,
                b.len()
            ),
        ));
    }
    let frame = r.u64();
    let t = r.f64();
    let [x, y, phi, phi_unwrapped, vx, vy, omega] = std::array::from_fn(|_| r.f64());
    let [sx, sy, sphi, svx, svy, somega] = std::array::from_fn(|_| r.f64());
    let heading_observable = r.boolean("estimate.heading_observable")?;
    let [calibrated, has @ ..] = r.bits::<5>("estimate.calibration")?;
    r.zeros(6)?;
    let mut gains: [Option<GainEstimate>; 4] = std::array::from_fn(|i| {
        let (value, sigma) = (r.f64(), r.f64());
        // The weight follows at 432.
        has[i].then_some(GainEstimate {
            value,
            sigma,
            nominal_weight: f64::NAN,
        })
    });
    if !calibrated && gains.iter().any(Option::is_some) {
        return Err(WireError::new(
            "estimate.calibration",
            "a gain without calibration",
        ));
    }
    let command = decode_command(&mut r)?;
    let nis_dof = r.u8();
    let channels = ChannelsDto {
        x: r.code(&OUTCOMES, "diagnostics.channels.x")?,
        y: r.code(&OUTCOMES, "diagnostics.channels.y")?,
        vx: r.code(&OUTCOMES, "diagnostics.channels.vx")?,
        vy: r.code(&OUTCOMES, "diagnostics.channels.vy")?,
    };
    let gain = r.code(&GAINS, "diagnostics.gain")?;
    let [cared, warm] = r.bits("diagnostics.care")?;
    let care_fallback = r.boolean("diagnostics.care_fallback")?;
    let applied_source = r.code(&APPLIED_SOURCES, "diagnostics.applied.source")?;
    let health = r.code(&HEALTHS, "diagnostics.health")?;
    let reset = match r.u8() {
        0 => None,
        c => Some(
            *RESETS
                .get(usize::from(c) - 1)
                .ok_or_else(|| WireError::new("diagnostics.reset", format!("unknown code {c}")))?,
        ),
    };
    let revised = r.boolean("diagnostics.revised")?;
    let consistent = r.boolean("diagnostics.nis_window.consistent")?;
    let [stale_x, stale_y] = r.bits("diagnostics.stale")?;
    let [imp_x, imp_y, imp_v] = r.bits("diagnostics.implausible")?;
    r.zeros(1)?;
    let iterations = r.u32();
    let dof = r.u32();
    let care_fallbacks = r.u64();
    let nis = r.f64();
    let [ni_x, ni_y, ni_vx, ni_vy, residual] = std::array::from_fn(|_| r.opt());
    let noise_scale = r.f64();
    let (force, torque) = (r.f64(), r.f64());
    let (mean, lower, upper) = (r.f64(), r.f64(), r.opt());
    let fading = r.f64();
    for g in &mut gains {
        let w = r.f64();
        if let Some(g) = g {
            g.nominal_weight = w;
        }
    }
    debug_assert_eq!(r.at, ESTIMATE_LEN);
    let covariance = covariance.then(|| std::array::from_fn(|_| std::array::from_fn(|_| r.f64())));
    let controller_error = if with_error {
        r.at += 4;
        let text = std::str::from_utf8(&b[r.at..]).map_err(|e| {
            WireError::new("diagnostics.controller_error", format!("not UTF-8: {e}"))
        })?;
        Some(text.to_string())
    } else {
        None
    };
    let reply = EstimateReply {
        t,
        frame,
        estimate: EstimateDto {
            x,
            y,
            phi,
            phi_unwrapped,
            vx,
            vy,
            omega,
            std: StdDto {
                x: sx,
                y: sy,
                phi: sphi,
                vx: svx,
                vy: svy,
                omega: somega,
            },
            covariance,
            heading_observable,
            calibration: calibrated.then_some(CalibrationEstimate {
                thrust: gains[0],
                torque: gains[1],
                drag: gains[2],
                friction: gains[3],
            }),
        },
        command,
        diagnostics: DiagnosticsDto {
            nis,
            nis_dof,
            channels,
            gated: GatedDto::of(channels),
            normalized_innovation: InnovationDto {
                x: ni_x,
                y: ni_y,
                vx: ni_vx,
                vy: ni_vy,
            },
            gain,
            care: cared.then_some(CareDto {
                iterations,
                residual: residual.unwrap_or(f64::NAN),
                warm,
            }),
            care_fallback,
            care_fallbacks,
            noise_scale,
            fading,
            applied: AppliedOutDto {
                force,
                torque,
                source: applied_source,
            },
            health,
            revised,
            reset,
            nis_window: NisWindowDto {
                mean,
                lower,
                upper,
                dof,
                consistent,
            },
            stale: StaleDto {
                x: stale_x,
                y: stale_y,
            },
            implausible: ImplausibleDto {
                x: imp_x,
                y: imp_y,
                velocity: imp_v,
            },
            controller_error,
        },
    };
    Ok((seq, reply))
}

fn decode_overloaded(b: &[u8]) -> Result<WsOverloaded, WireError> {
    let (mut r, _, seq) = header(b, OVERLOADED_LEN, reply_flag::SEQ)?;
    if b.len() != OVERLOADED_LEN {
        return Err(WireError::new(
            "body",
            format!(
                "an overloaded answer has {OVERLOADED_LEN} bytes; this message has {}",
                b.len()
            ),
        ));
    }
    let frames = r.u64();
    let lateness = r.f64();
    let deadline = r.f64();
    let command = decode_command(&mut r)?;
    Ok(WsOverloaded {
        seq,
        frames,
        lateness,
        deadline,
        command,
    })
}

#[cfg(test)]
mod tests;

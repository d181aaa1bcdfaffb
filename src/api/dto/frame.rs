//! Wire types of measurement frames (SI) and their validation.
//!
//! A frame is `{"t", "x"?, "y"?, "vx"?, "vy"?, "applied"?}`; a batch is `{"frames": [...]}`.
//! `applied` is the input that acted over (t_prev, t], either `{"force", "torque"}` (N, N·m) or
//! `{"amplitudes": {"fwd", "ccw", "cw"}}` (m, mapped through the swimmer's tubes); without it
//! the session's last issued command is assumed.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::config::InitialDto;
use super::ws::WsOp;
use crate::api::problem::{ApiError, ProblemType};
use crate::estimate::{AppliedInput, Measurement};
use crate::session::{AppliedSpec, FrameInput, TubeAmplitudes};

/// Per-tube bubble amplitudes, m (a tube set with 0 is off).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AmplitudesDto {
    /// Forward tube, m.
    pub fwd: f64,
    /// Counter-clockwise torque set, m.
    pub ccw: f64,
    /// Clockwise torque set, m.
    pub cw: f64,
}

/// The input applied since the previous frame: either `force` and `torque`, or `amplitudes`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AppliedDto {
    /// Generalised thrust, N (with `torque`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force: Option<f64>,
    /// Generalised torque, N·m (with `force`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque: Option<f64>,
    /// Per-tube amplitudes, m (instead of `force`/`torque`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub amplitudes: Option<AmplitudesDto>,
}

/// One ultrasound frame (SI). x and y may arrive separately; a frame with neither only
/// predicts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FrameDto {
    /// Time, s; strictly increasing per session.
    pub t: f64,
    /// x from transducer 1, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<f64>,
    /// y from transducer 2, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    /// Finite-difference ẋ, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vx: Option<f64>,
    /// Finite-difference ẏ, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vy: Option<f64>,
    /// Input applied over (t_prev, t]; default: the session's last issued command.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub applied: Option<AppliedDto>,
}

/// A batch of frames, fused atomically (all or none).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BatchDto {
    /// Frames in time order (1 … `max_batch_frames`).
    pub frames: Vec<FrameDto>,
}

/// Body of `POST /v1/sessions/{id}/measurements`: one frame or a batch.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[serde(untagged)]
pub enum MeasurementRequest {
    /// One frame.
    Frame(FrameDto),
    /// A batch.
    Batch(BatchDto),
}

/// What the parser reads for frames, over REST and WebSocket alike: one struct, so that
/// errors carry the field path instead of "did not match any variant", and the frame's members
/// are declared here and in [`FrameDto`] only. A REST body ([`MeasurementRequest`]) is one
/// frame or `frames`; a WebSocket message adds the envelope `op` and `seq` and, for op `reset`,
/// `initial` ([`super::ws::WsClientMessage`]), which a REST body refuses as unknown members.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameMessage {
    /// WebSocket operation.
    #[serde(default)]
    pub op: Option<WsOp>,
    /// WebSocket sequence number, echoed in the answer.
    #[serde(default)]
    pub seq: Option<u64>,
    /// Time of a single frame.
    #[serde(default)]
    pub t: Option<f64>,
    /// x.
    #[serde(default)]
    pub x: Option<f64>,
    /// y.
    #[serde(default)]
    pub y: Option<f64>,
    /// ẋ.
    #[serde(default)]
    pub vx: Option<f64>,
    /// ẏ.
    #[serde(default)]
    pub vy: Option<f64>,
    /// Applied input of a single frame.
    #[serde(default)]
    pub applied: Option<AppliedDto>,
    /// Batch.
    #[serde(default)]
    pub frames: Option<Vec<FrameDto>>,
    /// New initial state (WebSocket op `reset`).
    #[serde(default)]
    pub initial: Option<InitialDto>,
}

/// Validated frames.
#[derive(Debug, Clone, PartialEq)]
pub enum Frames {
    /// One frame.
    Single(FrameInput),
    /// A batch.
    Batch(Vec<FrameInput>),
}

impl FrameMessage {
    /// A REST body: refuses the WebSocket envelope, as any unknown member.
    pub fn rest_body(self) -> Result<Self, ApiError> {
        let envelope = [
            ("op", self.op.is_some()),
            ("seq", self.seq.is_some()),
            ("initial", self.initial.is_some()),
        ];
        match envelope.iter().find(|(_, set)| *set) {
            Some((name, _)) => Err(ApiError::new(
                ProblemType::InvalidField,
                format!(
                    "unknown field `{name}`, expected one of `t`, `x`, `y`, `vx`, `vy`, `applied`, `frames` (`{name}` belongs to the WebSocket stream)"
                ),
                name,
            )),
            None => Ok(self),
        }
    }

    /// True when no frame member is set (a WebSocket `reset`).
    pub fn has_no_frame(&self) -> bool {
        let single = [self.x, self.y, self.vx, self.vy, self.t];
        single.iter().all(Option::is_none) && self.applied.is_none() && self.frames.is_none()
    }

    /// Validates; `max_batch` bounds the batch length.
    pub fn into_frames(self, max_batch: usize) -> Result<Frames, ApiError> {
        match self.frames {
            Some(frames) => {
                let single = [self.x, self.y, self.vx, self.vy, self.t];
                if single.iter().any(Option::is_some) || self.applied.is_some() {
                    return Err(ApiError::new(
                        ProblemType::InvalidField,
                        "a batch carries only `frames`; put t, x, y, … inside each frame",
                        "frames",
                    ));
                }
                batch(&frames, max_batch).map(Frames::Batch)
            }
            None => {
                let t = self.t.ok_or_else(|| {
                    ApiError::new(
                        ProblemType::InvalidField,
                        "missing field `t` (or `frames` for a batch)",
                        "t",
                    )
                })?;
                FrameDto {
                    t,
                    x: self.x,
                    y: self.y,
                    vx: self.vx,
                    vy: self.vy,
                    applied: self.applied,
                }
                .validate()
                .map(Frames::Single)
            }
        }
    }
}

/// Validates a batch: 1 ≤ len ≤ `max_batch`, each frame valid (errors name `frames[i].…`).
pub fn batch(frames: &[FrameDto], max_batch: usize) -> Result<Vec<FrameInput>, ApiError> {
    if frames.is_empty() {
        return Err(ApiError::new(
            ProblemType::InvalidField,
            "a batch needs at least one frame",
            "frames",
        ));
    }
    if frames.len() > max_batch {
        return Err(ApiError::new(
            ProblemType::InvalidField,
            format!(
                "{} frames exceed the limit of {max_batch} per batch",
                frames.len()
            ),
            "frames",
        ));
    }
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            f.validate()
                .map_err(|e| e.under(&format!("frames[{i}]")).at_index(i))
        })
        .collect()
}

fn non_finite(field: &str) -> ApiError {
    ApiError::new(
        ProblemType::NonFinite,
        format!("{field} must be finite"),
        field,
    )
}

impl FrameDto {
    /// Checks values and the shape of `applied`.
    pub fn validate(&self) -> Result<FrameInput, ApiError> {
        let named = [
            ("t", Some(self.t)),
            ("x", self.x),
            ("y", self.y),
            ("vx", self.vx),
            ("vy", self.vy),
        ];
        for (name, v) in named {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(non_finite(name));
            }
        }
        let applied = self.applied.as_ref().map(applied_spec).transpose()?;
        Ok(FrameInput {
            t: self.t,
            z: Measurement {
                x: self.x,
                y: self.y,
                vx: self.vx,
                vy: self.vy,
            },
            applied,
        })
    }
}

fn applied_spec(a: &AppliedDto) -> Result<AppliedSpec, ApiError> {
    let invalid = |msg: &str, field: &str| ApiError::new(ProblemType::InvalidField, msg, field);
    match (a.force, a.torque, a.amplitudes) {
        (None, None, Some(am)) => {
            for (name, v) in [("fwd", am.fwd), ("ccw", am.ccw), ("cw", am.cw)] {
                let field = format!("applied.amplitudes.{name}");
                if !v.is_finite() {
                    return Err(non_finite(&field));
                }
                if v < 0.0 {
                    return Err(invalid("amplitudes must not be negative", &field));
                }
            }
            Ok(AppliedSpec::Amplitudes(TubeAmplitudes {
                fwd: am.fwd,
                ccw: am.ccw,
                cw: am.cw,
            }))
        }
        (Some(force), Some(torque), None) => {
            if !force.is_finite() {
                return Err(non_finite("applied.force"));
            }
            if !torque.is_finite() {
                return Err(non_finite("applied.torque"));
            }
            Ok(AppliedSpec::Force(AppliedInput { force, torque }))
        }
        (_, _, Some(_)) => Err(invalid(
            "give either `force` and `torque` or `amplitudes`, not both",
            "applied",
        )),
        (Some(_), None, None) => Err(invalid("`torque` must accompany `force`", "applied.torque")),
        (None, Some(_), None) => Err(invalid("`force` must accompany `torque`", "applied.force")),
        (None, None, None) => Err(invalid(
            "`applied` needs `force` and `torque`, or `amplitudes`",
            "applied",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::problem::parse_json;

    fn frames(s: &str) -> Result<Frames, ApiError> {
        parse_json::<FrameMessage>(s.as_bytes())?
            .rest_body()?
            .into_frames(3)
    }

    #[test]
    fn single_and_batch() {
        let Frames::Single(f) =
            frames(r#"{"t": 1, "x": 1e-3, "applied": {"force": 1e-9, "torque": 0}}"#).unwrap()
        else {
            panic!()
        };
        assert_eq!(f.z.y, None);
        assert!(matches!(f.applied, Some(AppliedSpec::Force(_))));
        let Frames::Batch(b) =
            frames(r#"{"frames": [{"t": 1}, {"t": 2, "applied": {"amplitudes": {"fwd": 1e-6}}}]}"#)
                .unwrap()
        else {
            panic!()
        };
        assert_eq!(b.len(), 2);
    }

    #[test]
    fn errors_name_fields() {
        let field = |s: &str| frames(s).unwrap_err().problem.errors[0].field.clone();
        assert_eq!(field(r#"{"x": 1}"#), "t");
        assert_eq!(
            field(r#"{"t": 1, "applied": {"force": 1}}"#),
            "applied.torque"
        );
        assert_eq!(
            field(r#"{"frames": [{"t": 1}, {"t": 2, "applied": {"amplitudes": {"cw": -1}}}]}"#),
            "frames[1].applied.amplitudes.cw"
        );
        assert_eq!(
            frames(r#"{"frames": [{"t": 1}, {"t": 2, "applied": {}}]}"#)
                .unwrap_err()
                .problem
                .index,
            Some(1)
        );
        assert_eq!(field(r#"{"frames": []}"#), "frames");
        assert_eq!(
            field(r#"{"frames": [{"t": 1}, {"t": 2}, {"t": 3}, {"t": 4}]}"#),
            "frames"
        );
        assert_eq!(field(r#"{"t": 1, "frames": [{"t": 1}]}"#), "frames");
        assert_eq!(field(r#"{"t": 1, "z": 3}"#), "z");
        assert_eq!(field(r#"{"t": 1, "seq": 3}"#), "seq");
        assert_eq!(field(r#"{"op": "frame", "t": 1}"#), "op");
    }
}

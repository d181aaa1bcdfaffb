//! Messy measurement streams through the real server (issue #5): per-axis frames with their
//! own timestamps, 15 % drop-outs, 2 % outliers of 10σ, bursts of late frames (and a few
//! frames too late for the rewind window), a frozen tracker (one axis repeats its value for
//! 2 s), a thrust-off hold, and a heading that crosses φ = 0 (wrapped and unwrapped) and
//! makes many turns, streamed over the WebSocket to `ekf` and `sdc` sessions.
//!
//! Checks: every reply is an estimate or an expected too-late refusal, every reply matches
//! the OpenAPI schema and every number in it is finite (a NaN would reach the wire as
//! `null`), heading σ grows while the swimmer is at rest, the server's counters agree with
//! the replies, and the messy run's position RMSE is at most 2× the clean run's on the same
//! truth. `cargo test --release --test messy_streams -- --nocapture` prints the table.

mod common;

use std::collections::BTreeMap;

use common::{Ws, recv, send, spawn};
use microswim::model::SwimmerParams;
use microswim::sim::rng::Rng;
use microswim::sim::{InputSchedule, InputSegment, OpenLoop};
use serde_json::{Value, json};

/// Ultrasound σ per axis, m: the sessions are configured with it and the noise is drawn with it.
const SIGMA: f64 = 5e-5;
/// Transducer frame rate, Hz.
const RATE: f64 = 30.0;
/// Simulation grid: 10 points per frame, so y is read 1/300 s after x.
const SUB: usize = 10;
/// Duration, s.
const DURATION: f64 = 62.0;
/// Thrust-off hold, s: the swimmer comes to rest (within 1 s) and heading is unobservable.
/// It is long because σφ first *falls* for ≈ 7 s at rest: the position fixes still hold
/// information about the heading from the motion before the stop (the φ–position
/// cross-covariance), which the filter rightly absorbs; only then does σφ grow.
const HOLD: [f64; 2] = [24.0, 36.0];
/// σφ must grow from this time to the end of the hold, s.
const HOLD_GROWTH_FROM: f64 = 32.0;
/// The x tracker freezes (repeats its last value) over this interval, s.
const FROZEN: [f64; 2] = [12.0, 14.0];
/// Rewind window of the sessions, frames.
const REWIND: usize = 15;
/// Scoring starts after the initial transient, s.
const SCORE_FROM: f64 = 2.0;
/// Initial heading, rad: the heading crosses 0 within the first second.
const PHI0: f64 = -0.5;

/// Truth on the simulation grid and the input applied over each grid interval.
struct Truth {
    t: Vec<f64>,
    x: Vec<f64>,
    y: Vec<f64>,
    phi: Vec<f64>,
    speed: Vec<f64>,
    /// (force, torque) applied from grid point i to i+1 (ZOH of the simulator).
    input: Vec<(f64, f64)>,
}

impl Truth {
    fn index(&self, t: f64) -> usize {
        self.t.partition_point(|&s| s <= t).saturating_sub(1)
    }

    /// Linear interpolation of (x, y, φ) at `t`.
    fn at(&self, t: f64) -> (f64, f64, f64) {
        let i = self.index(t).min(self.t.len() - 2);
        let w = ((t - self.t[i]) / (self.t[i + 1] - self.t[i])).clamp(0.0, 1.0);
        let lerp = |v: &[f64]| v[i] + w * (v[i + 1] - v[i]);
        (lerp(&self.x), lerp(&self.y), lerp(&self.phi))
    }
}

/// Steady surge 0.5 mm/s at yaw rate +0.8 rad/s (R = 0.63 mm) for 24 s, a 12 s thrust-off
/// hold, then −0.8 rad/s for 26 s: the unwrapped heading climbs from −0.5 to ≈ 18.7 rad,
/// comes back through 0 and ends near −2.1 rad; about 6.3 turns in all.
fn schedule(p: &SwimmerParams) -> InputSchedule {
    let v1 = 0.5e-3;
    let force = p.xv1 * v1 + p.friction[0] * (v1 / p.friction_eps[0]).tanh();
    let torque = |w: f64| p.nv3 * w + p.friction[2] * (w / p.friction_eps[1]).tanh();
    let seg = |t, force, torque| InputSegment { t, force, torque };
    InputSchedule {
        segments: vec![
            seg(0.0, force, torque(0.8)),
            seg(HOLD[0], 0.0, 0.0),
            seg(HOLD[1], force, torque(-0.8)),
        ],
    }
}

fn truth() -> Truth {
    let params = SwimmerParams::default_preset();
    let mut sim = OpenLoop::circle(params, 5);
    sim.inputs = schedule(&params);
    sim.duration = DURATION;
    sim.start[2] = PHI0;
    sim.ultrasound.rate = RATE * SUB as f64;
    let (run, _) = sim.run();
    let mut tr = Truth {
        t: vec![],
        x: vec![],
        y: vec![],
        phi: vec![],
        speed: vec![],
        input: vec![],
    };
    for f in &run.frames {
        let s = f.truth.expect("simulated runs carry truth");
        tr.t.push(f.t);
        tr.x.push(s.x);
        tr.y.push(s.y);
        tr.phi.push(s.phi);
        tr.speed.push(s.vx.hypot(s.vy));
        tr.input.push((f.force, f.torque));
    }
    tr
}

/// One per-axis (or two-axis) frame as sent.
#[derive(Debug, Clone, Copy)]
struct Frame {
    t: f64,
    x: Option<f64>,
    y: Option<f64>,
    /// Input over (previous frame in time order, t].
    applied: (f64, f64),
}

/// What the messy stream contains, in per-axis readings (frozen: repeats after the first).
#[derive(Debug, Default, Clone, Copy)]
struct Injected {
    dropped: usize,
    outliers: usize,
    frozen: usize,
    late: usize,
    too_late: usize,
}

/// The random draws of one frame index k (noise per axis, drop-out, outlier jump). The clean
/// and the messy streams use the same draws, so they differ only in the mess.
struct Draw {
    nx: f64,
    ny: f64,
    drop: [bool; 2],
    outlier: [Option<f64>; 2],
}

fn draws(n: usize) -> Vec<Draw> {
    let mut rng = Rng::new(0x5EED_0005);
    (0..n)
        .map(|_| {
            let nx = rng.normal() * SIGMA;
            let ny = rng.normal() * SIGMA;
            let mut drop = [false; 2];
            let mut outlier = [None; 2];
            for a in 0..2 {
                drop[a] = rng.chance(0.15);
                let is_out = rng.chance(0.02);
                let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
                outlier[a] = is_out.then_some(sign * 10.0 * SIGMA);
            }
            Draw {
                nx,
                ny,
                drop,
                outlier,
            }
        })
        .collect()
}

/// Gives every frame (in time order) the input over the interval since the previous one.
fn with_inputs(tr: &Truth, mut frames: Vec<Frame>) -> Vec<Frame> {
    let mut prev = None;
    for f in &mut frames {
        let from = prev.unwrap_or(f.t);
        f.applied = tr.input[tr.index(from)];
        prev = Some(f.t);
    }
    frames
}

/// Both axes at every frame time, positions only.
fn clean_stream(tr: &Truth, d: &[Draw]) -> Vec<Frame> {
    let frames = d
        .iter()
        .enumerate()
        .map(|(k, d)| {
            let i = k * SUB;
            Frame {
                t: tr.t[i],
                x: Some(tr.x[i] + d.nx),
                y: Some(tr.y[i] + d.ny),
                applied: (0.0, 0.0),
            }
        })
        .collect();
    with_inputs(tr, frames)
}

/// x at k/30 s, y one grid step (3.3 ms) later, each axis its own frame; drop-outs, outliers
/// and the frozen x tracker applied. Returned in time order.
fn messy_in_time_order(tr: &Truth, d: &[Draw], inj: &mut Injected) -> Vec<Frame> {
    let mut frames = Vec::new();
    let mut frozen_value = None;
    for (k, d) in d.iter().enumerate() {
        for axis in 0..2 {
            let i = k * SUB + axis;
            let t = tr.t[i];
            let freeze = axis == 0 && (FROZEN[0]..FROZEN[1]).contains(&t);
            let value = if let (true, Some(v)) = (freeze, frozen_value) {
                inj.frozen += 1;
                v
            } else if d.drop[axis] {
                inj.dropped += 1;
                continue;
            } else {
                let (truth, noise) = if axis == 0 {
                    (tr.x[i], d.nx)
                } else {
                    (tr.y[i], d.ny)
                };
                let jump = d.outlier[axis].unwrap_or(0.0);
                inj.outliers += usize::from(jump != 0.0);
                truth + noise + jump
            };
            if freeze {
                frozen_value.get_or_insert(value);
            }
            let (x, y) = if axis == 0 {
                (Some(value), None)
            } else {
                (None, Some(value))
            };
            frames.push(Frame {
                t,
                x,
                y,
                applied: (0.0, 0.0),
            });
        }
    }
    with_inputs(tr, frames)
}

/// Arrival order: every ≈ 3 s a burst of 3–5 frames is held back and sent after 3–6 later
/// ones (inside the rewind window); twice a single frame arrives 40 frames late (outside it).
fn shuffle_late(frames: Vec<Frame>, inj: &mut Injected) -> Vec<(Frame, bool)> {
    let mut rng = Rng::new(0x1A7E);
    let mut out: Vec<(Frame, bool)> = frames.into_iter().map(|f| (f, false)).collect();
    let mut next_burst = 3.0;
    let mut i = 0;
    while i + 60 < out.len() {
        let t = out[i].0.t;
        if (t > 40.0 && inj.too_late == 0) || (t > 50.0 && inj.too_late == 1) {
            let f = out.remove(i);
            out.insert(i + 40, (f.0, true));
            inj.too_late += 1;
            i += 41;
            continue;
        }
        if t >= next_burst {
            let len = 3 + (rng.next_u64() % 3) as usize;
            let delay = 3 + (rng.next_u64() % 4) as usize;
            assert!(len + delay < REWIND);
            let burst: Vec<_> = out.drain(i..i + len).collect();
            for (j, f) in burst.into_iter().enumerate() {
                out.insert(i + delay + j, (f.0, true));
            }
            inj.late += len;
            next_burst += 3.0;
            i += len + delay;
            continue;
        }
        i += 1;
    }
    out
}

/// Every number finite; `null` only where the schema allows it for a real reason.
fn assert_finite(v: &Value, path: &str) {
    match v {
        Value::Number(n) => {
            let f = n.as_f64().expect("number");
            assert!(f.is_finite(), "{path}: {f}");
        }
        Value::Null => {
            const NULLABLE: [&str; 6] = [
                "seq",
                "diagnostics.care",
                "diagnostics.reset",
                "diagnostics.controller_error",
                "diagnostics.nis_window.upper",
                "command.tracking",
            ];
            assert!(
                NULLABLE.contains(&path),
                "{path} is null (a NaN on the wire?)"
            );
        }
        Value::Array(a) => a
            .iter()
            .enumerate()
            .for_each(|(i, x)| assert_finite(x, &format!("{path}[{i}]"))),
        Value::Object(m) => m.iter().for_each(|(k, x)| {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            assert_finite(x, &p)
        }),
        _ => {}
    }
}

#[derive(Debug, Default)]
struct Outcome {
    pos_rmse: f64,
    phi_rmse: f64,
    scored: usize,
    replies: usize,
    refused_too_late: usize,
    revised: usize,
    gated: usize,
    reacquired: usize,
    stale: usize,
    resets: usize,
    health: BTreeMap<String, usize>,
    /// σφ over the hold once at rest: first, minimum, at `HOLD_GROWTH_FROM`, last (rad).
    hold_sigma_phi: [f64; 4],
    /// Replies at rest that claimed heading observable.
    hold_observable: usize,
    counters: Value,
}

async fn run(
    app: &common::TestApp,
    spec: &Value,
    kind: &str,
    frames: &[(Frame, bool)],
    tr: &Truth,
) -> Outcome {
    let id = app
        .create(json!({
            "estimator": {"kind": kind, "filter": {"noise": {"sigma_pos": SIGMA}}},
            "initial": {"x": tr.x[0], "y": tr.y[0], "phi": PHI0,
                        "sigma_pos": SIGMA, "sigma_phi": 0.1},
            "robust": {"rewind_frames": REWIND},
        }))
        .await;
    let mut ws: Ws = app.ws(&id).await;
    let mut o = Outcome::default();
    let (mut se_pos, mut se_phi) = (0.0, 0.0);
    let mut hold = [f64::NAN, f64::INFINITY, f64::NAN, f64::NAN];
    for (seq, (f, late)) in frames.iter().enumerate() {
        let mut msg = json!({"op": "frame", "seq": seq, "t": f.t,
                             "applied": {"force": f.applied.0, "torque": f.applied.1}});
        if let Some(x) = f.x {
            msg["x"] = json!(x);
        }
        if let Some(y) = f.y {
            msg["y"] = json!(y);
        }
        send(&mut ws, msg).await;
        let r = recv(&mut ws).await;
        assert_eq!(r["seq"], seq, "{r}");
        common::validate(spec, "WsServerMessage", &r).unwrap_or_else(|e| panic!("{e}: {r}"));
        if r["op"] == "error" {
            // The only refusal expected: a frame older than the rewind window.
            assert!(*late, "refused an in-order frame at t = {}: {r}", f.t);
            assert_eq!(
                r["error"]["type"], "urn:microswim:problem:time-not-increasing",
                "{r}"
            );
            assert_eq!(r["error"]["errors"][0]["field"], "t", "{r}");
            o.refused_too_late += 1;
            continue;
        }
        assert_eq!(r["op"], "estimate", "{r}");
        assert_finite(&r, "");
        o.replies += 1;
        let d = &r["diagnostics"];
        let revised = d["revised"].as_bool().unwrap();
        assert_eq!(revised, *late, "t = {}: {r}", f.t);
        o.revised += usize::from(revised);
        *o.health
            .entry(d["health"].as_str().unwrap().to_string())
            .or_default() += 1;
        o.resets += usize::from(!d["reset"].is_null());
        o.stale += [&d["stale"]["x"], &d["stale"]["y"]]
            .iter()
            .filter(|s| s.as_bool().unwrap())
            .count();
        if !revised {
            // A revised reply shows the channels of the window's newest frame, not this one.
            for c in ["x", "y"] {
                o.gated += usize::from(d["channels"][c] == "gated");
                o.reacquired += usize::from(d["channels"][c] == "reacquired");
            }
        }
        let t = r["t"].as_f64().unwrap();
        let e = &r["estimate"];
        let (tx, ty, tphi) = tr.at(t);
        let (ex, ey) = (e["x"].as_f64().unwrap(), e["y"].as_f64().unwrap());
        let ephi = e["phi_unwrapped"].as_f64().unwrap();
        if t >= SCORE_FROM {
            se_pos += (ex - tx).powi(2) + (ey - ty).powi(2);
            se_phi += microswim::estimate::wrap_angle(ephi - tphi).powi(2);
            o.scored += 1;
        }
        // Heading σ over the hold, once the swimmer has come to rest.
        let sphi = e["std"]["phi"].as_f64().unwrap();
        if (HOLD[0] + 1.0..HOLD[1]).contains(&t) {
            assert!(tr.speed[tr.index(t)] < 1e-6, "swimmer still moving at {t}");
            if hold[0].is_nan() {
                hold[0] = sphi;
            }
            hold[1] = hold[1].min(sphi);
            if t >= HOLD_GROWTH_FROM && hold[2].is_nan() {
                hold[2] = sphi;
            }
            hold[3] = sphi;
            o.hold_observable += usize::from(e["heading_observable"] == true);
        }
    }
    ws.close(None).await.unwrap();
    let s = app.session(&id).await;
    o.counters = s["robust_counters"].clone();
    o.pos_rmse = (se_pos / o.scored as f64).sqrt();
    o.phi_rmse = (se_phi / o.scored as f64).sqrt();
    o.hold_sigma_phi = hold;
    let del = app
        .client
        .delete(app.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .unwrap();
    assert!(del.status().is_success());
    o
}

#[tokio::test]
async fn messy_streams_stay_finite_and_within_twice_the_clean_error() {
    let tr = truth();
    let n = (DURATION * RATE) as usize; // frames 0 … n−1 (the last grid point is unused)
    let d = draws(n);
    let clean: Vec<(Frame, bool)> = clean_stream(&tr, &d)
        .into_iter()
        .map(|f| (f, false))
        .collect();
    let mut inj = Injected::default();
    let messy = shuffle_late(messy_in_time_order(&tr, &d, &mut inj), &mut inj);

    // The truth does what the scenario claims.
    let phi_max = tr.phi.iter().cloned().fold(f64::MIN, f64::max);
    let phi_end = *tr.phi.last().unwrap();
    let turns = ((phi_max - PHI0) + (phi_max - phi_end)) / std::f64::consts::TAU;
    assert!(turns > 6.0, "{turns} turns");
    assert!(phi_end < -1.0, "unwrapped heading ends at {phi_end}");
    assert!(PHI0 < 0.0 && phi_end < 0.0 && phi_max > 0.0);

    let app = spawn(common::config()).await;
    let spec = common::spec();
    let mut table = Vec::new();
    for kind in ["ekf", "sdc"] {
        let c = run(&app, &spec, kind, &clean, &tr).await;
        let m = run(&app, &spec, kind, &messy, &tr).await;
        table.push((kind, c, m));
    }
    app.stop().await;

    eprintln!(
        "truth: {DURATION} s, {turns:.1} turns, unwrapped φ {PHI0} → {phi_max:.2} → {phi_end:.2} rad; \
         injected (messy, per-axis readings): {inj:?} of {} readings",
        2 * n
    );
    eprintln!(
        "{:<4} {:<5} {:>7} {:>9} {:>9} {:>6} {:>7} {:>6} {:>6} {:>6} {:>6} {:<31}  health / server counters",
        "est",
        "run",
        "replies",
        "pos µm",
        "φ mrad",
        "gated",
        "reacq",
        "stale",
        "revis",
        "late!",
        "reset",
        "σφ at rest: first/min/@32s/end"
    );
    for (kind, c, m) in &table {
        for (name, o) in [("clean", c), ("messy", m)] {
            eprintln!(
                "{kind:<4} {name:<5} {:>7} {:>9.1} {:>9.1} {:>6} {:>7} {:>6} {:>6} {:>6} {:>6} {:.5}/{:.5}/{:.5}/{:.5}  {:?} {}",
                o.replies,
                o.pos_rmse * 1e6,
                o.phi_rmse * 1e3,
                o.gated,
                o.reacquired,
                o.stale,
                o.revised,
                o.refused_too_late,
                o.resets,
                o.hold_sigma_phi[0],
                o.hold_sigma_phi[1],
                o.hold_sigma_phi[2],
                o.hold_sigma_phi[3],
                o.health,
                o.counters
            );
        }
        eprintln!(
            "{kind}: messy/clean position RMSE = {:.2}",
            m.pos_rmse / c.pos_rmse
        );
    }

    for (kind, c, m) in &table {
        // Clean: nothing refused, late, stale or reset.
        assert_eq!(c.replies, clean.len(), "{kind}");
        assert_eq!(c.refused_too_late, 0, "{kind}");
        assert_eq!(c.resets, 0, "{kind} clean run was reset");
        assert_eq!(
            c.counters,
            json!({"late_accepted": 0, "too_late": 0, "resets": 0, "stale_readings": 0}),
            "{kind}"
        );
        // Messy: exactly the too-late frames refused, every other late frame re-run.
        assert_eq!(m.refused_too_late, inj.too_late, "{kind}");
        assert_eq!(m.replies + m.refused_too_late, messy.len(), "{kind}");
        assert_eq!(m.revised, inj.late, "{kind}");
        assert_eq!(m.counters["late_accepted"], inj.late, "{kind}");
        assert_eq!(m.counters["too_late"], inj.too_late, "{kind}");
        assert_eq!(m.counters["resets"], m.resets, "{kind}");
        assert_eq!(m.counters["stale_readings"], m.stale, "{kind}");
        // The frozen x tracker: every repeat from the `stale_repeats`-th (3rd) on is ignored.
        assert_eq!(
            m.stale,
            inj.frozen - 1,
            "{kind}: frozen axis not (fully) detected"
        );
        assert!(m.gated > 0, "{kind}: outliers were not gated");
        // Heading is unobservable at rest: the replies say so, and once the information left
        // from the motion is absorbed σφ grows (it must not keep shrinking at rest).
        for (name, o) in [("clean", c), ("messy", m)] {
            assert_eq!(
                o.hold_observable, 0,
                "{kind} {name}: heading observable at rest"
            );
            let [_, _, mid, end] = o.hold_sigma_phi;
            assert!(end > mid, "{kind} {name}: σφ {mid} → {end} at rest");
        }
        assert!(
            m.pos_rmse <= 2.0 * c.pos_rmse,
            "{kind}: messy RMSE {:.1} µm > 2 × clean {:.1} µm",
            m.pos_rmse * 1e6,
            c.pos_rmse * 1e6
        );
    }
}

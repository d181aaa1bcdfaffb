//! `microswim demo`: a virtual swimmer. The simulated plant and ultrasound of `crate::sim`
//! (the circle scenario, default preset) streamed at 30 frames/s to a running service as a
//! client of its real API: a session created over REST, frames over the WebSocket, so that the
//! dashboard shows a live session at once and a lab can rehearse without a tank. `serve --demo`
//! starts one against the service itself. `--thrust-gain`, `--torque-gain` and `--dropout`
//! make the simulated tank differ from the model the frames report, as a real one does.
//!
//! `--closed-loop`: the session gets the tracking controller (figure-8 reference) and the
//! simulated plant is driven by the commands the service answers, frame by frame: each frame
//! reports the amplitudes the plant received since the previous one, the reply's command
//! amplitudes drive it until the next. A rehearsal of a controlled experiment without a tank.

use std::time::Duration;

use clap::Args;
use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::control::Reference;
use crate::model::SwimmerParams;
use crate::model::integrate::propagate;
use crate::model::propulsion::{InputSwitch, TubeAmplitudes};
use crate::sim::SIM_SUBSTEP;
use crate::sim::closed_loop::FIGURE8_MAX_AMPLITUDE;
use crate::sim::scenario::OpenLoop;
use crate::sim::sensors::{UltrasoundModel, UltrasoundTracker};
use crate::units;

/// `microswim demo`.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// The service.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// API key, when the service requires one.
    #[arg(long, env = "MICROSWIM_API_KEY", hide_env_values = true)]
    pub key: Option<String>,
    /// Estimator of the session: ekf, sdc or ukf.
    #[arg(long, default_value = "sdc")]
    pub estimator: String,
    /// Simulation seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Playback speed (1 = real time, 30 frames/s).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Runs to stream one after another (each a new session); 0 = forever.
    #[arg(long, default_value_t = 1)]
    pub runs: u64,
    /// The simulated tank's thrust over the thrust the frames report (a miscalibrated
    /// actuator: 0.93 is 7 % weaker than believed; 1 = the model).
    #[arg(long, default_value_t = 1.0)]
    pub thrust_gain: f64,
    /// The simulated tank's torque over the torque the frames report.
    #[arg(long, default_value_t = 1.0)]
    pub torque_gain: f64,
    /// Probability that an ultrasound axis drops a frame, in [0, 1).
    #[arg(long, default_value_t = 0.0)]
    pub dropout: f64,
    /// Steer the simulated swimmer with the service's commands (tracking controller,
    /// figure-8 reference) instead of replaying open-loop inputs.
    #[arg(long)]
    pub closed_loop: bool,
}

/// Length of a closed-loop run, s: one period of the default figure-8.
pub const CLOSED_LOOP_SECS: f64 = 40.0;

/// What a closed-loop run achieved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosedLoopOutcome {
    /// Frames exchanged.
    pub frames: usize,
    /// RMS distance of the simulated swimmer from the reference over the second half, m.
    pub rms_tracking: f64,
    /// Frames whose reply carried no controller command (refused or held), of all.
    pub uncommanded: usize,
}

impl DemoArgs {
    /// Checks the simulated tank's settings (open and closed loop alike).
    fn check_tank(&self) -> Result<(), String> {
        let gain_ok = |g: f64| g.is_finite() && (0.5..=2.0).contains(&g);
        if !gain_ok(self.thrust_gain) || !gain_ok(self.torque_gain) {
            return Err("--thrust-gain and --torque-gain must be in [0.5, 2]".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err("--dropout must be in [0, 1)".into());
        }
        Ok(())
    }

    /// The simulation these arguments ask for, run `k` (seed + k).
    fn scenario(&self, k: u64) -> Result<OpenLoop, String> {
        self.check_tank()?;
        let mut sim = OpenLoop::circle(SwimmerParams::default_preset(), self.seed + k);
        sim.mismatch.thrust = self.thrust_gain;
        sim.mismatch.torque = self.torque_gain;
        sim.ultrasound.dropout = self.dropout;
        Ok(sim)
    }
}

/// Runs the demo (blocking).
pub fn run(args: &DemoArgs) -> Result<(), String> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?
        .block_on(stream(args.clone()))
}

/// Streams `args.runs` simulated runs to the service.
pub async fn stream(args: DemoArgs) -> Result<(), String> {
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err("--speed must be positive".into());
    }
    let base = args.url.trim_end_matches('/').to_string();
    let host = base
        .strip_prefix("http://")
        .ok_or("--url must be http://HOST:PORT")?
        .to_string();
    let mut k = 0;
    while args.runs == 0 || k < args.runs {
        if args.closed_loop {
            let out = closed_loop(&args, &host, &base, k).await?;
            eprintln!(
                "demo: closed loop: {} frames, RMS tracking error over the second half {:.1} µm, {} frames without a command",
                out.frames,
                out.rms_tracking * 1e6,
                out.uncommanded
            );
            k += 1;
            continue;
        }
        let (run, _) = args.scenario(k)?.run();
        let first = run.frames.first().ok_or("the scenario produced no frame")?;
        let body = json!({
            "estimator": {"kind": args.estimator},
            "initial": {"x": first.x, "y": first.y},
        });
        let (id, mut ws) = open_session(&args, &host, &base, &body).await?;
        let period = Duration::from_secs_f64(1.0 / 30.0 / args.speed);
        let mut tick = tokio::time::interval(period);
        for (seq, f) in run.frames.iter().enumerate() {
            tick.tick().await;
            let mut msg = json!({"op": "frame", "seq": seq, "t": f.t,
                "applied": {"force": f.force, "torque": f.torque}});
            for (name, v) in [("x", f.x), ("y", f.y)] {
                if let Some(v) = v {
                    msg[name] = json!(v);
                }
            }
            exchange(&mut ws, seq, &msg).await?;
        }
        let _ = ws.close(None).await;
        eprintln!("demo: session {id}: {} frames streamed", run.frames.len());
        k += 1;
    }
    Ok(())
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Creates a session from `body` and opens its stream.
async fn open_session(
    args: &DemoArgs,
    host: &str,
    base: &str,
    body: &Value,
) -> Result<(String, Ws), String> {
    let created = post(host, "/v1/sessions", args.key.as_deref(), body).await?;
    let id = created["id"]
        .as_str()
        .ok_or("no session id in the answer")?
        .to_string();
    eprintln!("demo: session {id}: watch it at {base}/?session={id}");
    let mut req = format!("ws://{host}/v1/sessions/{id}/stream")
        .into_client_request()
        .map_err(|e| e.to_string())?;
    if let Some(key) = &args.key {
        let v = format!("Bearer {key}").parse().map_err(|_| "bad key")?;
        req.headers_mut().insert("authorization", v);
    }
    let (ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .map_err(|e| format!("stream: {e}"))?;
    Ok((id, ws))
}

/// Sends frame `seq` and waits for its answer: the estimate reply, or `None` when the frame
/// was refused (said on stderr). Pings are answered by the library.
async fn exchange(ws: &mut Ws, seq: usize, msg: &Value) -> Result<Option<Value>, String> {
    ws.send(Message::text(msg.to_string()))
        .await
        .map_err(|e| format!("stream: {e}"))?;
    loop {
        match ws.next().await {
            Some(Ok(Message::Text(t))) => {
                let v: Value = serde_json::from_str(&t).unwrap_or(Value::Null);
                if v["op"] == "error" {
                    eprintln!("demo: frame {seq} refused: {}", v["error"]["detail"]);
                    return Ok(None);
                }
                if v["op"] == "estimate" {
                    return Ok(Some(v));
                }
            }
            Some(Ok(Message::Close(c))) => return Err(format!("stream closed: {c:?}")),
            Some(Ok(_)) => {}
            Some(Err(e)) => return Err(format!("stream: {e}")),
            None => return Err("stream ended".into()),
        }
    }
}

/// The amplitudes of a reply's command (all off when absent or malformed).
fn command_amplitudes(reply: &Value) -> Option<TubeAmplitudes> {
    let a = &reply["command"]["amplitudes"];
    let get = |k: &str| a[k].as_f64().filter(|v| v.is_finite() && *v >= 0.0);
    Some(TubeAmplitudes {
        fwd: get("fwd")?,
        ccw: get("ccw")?,
        cw: get("cw")?,
    })
}

/// One closed-loop run `k` (seed + k): the service's controller steers the simulated plant
/// (default preset, this demo's thrust and torque gains, the figure-8 reference from its start
/// pose) through the amplitudes it answers.
pub async fn closed_loop(
    args: &DemoArgs,
    host: &str,
    base: &str,
    k: u64,
) -> Result<ClosedLoopOutcome, String> {
    args.check_tank()?;
    let params = SwimmerParams::default_preset();
    let plant = params.to_plant();
    let reference = Reference::default();
    let sig0 = reference.signals(&plant, 0.0).map_err(|e| e.to_string())?;
    let (x0, y0) = (sig0.p[0] / units::LENGTH, sig0.p[1] / units::LENGTH);
    let body = json!({
        "estimator": {"kind": args.estimator},
        "initial": {"x": x0, "y": y0, "phi": sig0.phi, "sigma_phi": 0.1},
        "controller": {"switch": {"max_amplitude": FIGURE8_MAX_AMPLITUDE}},
    });
    let (id, mut ws) = open_session(args, host, base, &body).await?;
    let ultrasound = UltrasoundModel {
        dropout: args.dropout,
        ..UltrasoundModel::default()
    };
    let mut tracker = UltrasoundTracker::new(ultrasound, args.seed + k);
    let dt = 1.0 / ultrasound.rate;
    let n = (CLOSED_LOOP_SECS * ultrasound.rate).round() as usize;
    let mut q = crate::model::State::new(sig0.p[0], 0.0, sig0.p[1], 0.0, sig0.phi, 0.0);
    let mut amps = TubeAmplitudes::default();
    let (mut sq, mut counted, mut uncommanded) = (0.0, 0usize, 0usize);
    let period = Duration::from_secs_f64(dt / args.speed);
    let mut tick = tokio::time::interval(period);
    for seq in 0..=n {
        tick.tick().await;
        let t = seq as f64 * dt;
        let si = units::state_to_si(&q);
        let reading = tracker.read(t, [si[0], si[2]]);
        let mut msg = json!({"op": "frame", "seq": seq, "t": t,
            "applied": {"amplitudes": {"fwd": amps.fwd, "ccw": amps.ccw, "cw": amps.cw}}});
        for (name, v) in [("x", reading.pos[0]), ("y", reading.pos[1])] {
            if let Some(v) = v {
                msg[name] = json!(v);
            }
        }
        let reply = exchange(&mut ws, seq, &msg).await?;
        amps = match reply.as_ref().and_then(command_amplitudes) {
            Some(a) => a,
            None => {
                uncommanded += 1;
                TubeAmplitudes::default()
            }
        };
        if seq >= n / 2 {
            let r = reference.signals(&plant, t).map_err(|e| e.to_string())?;
            let (ex, ey) = (
                si[0] - r.p[0] / units::LENGTH,
                si[2] - r.p[1] / units::LENGTH,
            );
            sq += ex * ex + ey * ey;
            counted += 1;
        }
        // The tank: the commanded amplitudes through the tubes, off by the demo's gains.
        let mut u = InputSwitch::forward(&params.tubes, &amps);
        u.force *= args.thrust_gain;
        u.torque *= args.torque_gain;
        q = propagate(&plant, &q, u, dt, SIM_SUBSTEP);
    }
    let _ = ws.close(None).await;
    eprintln!("demo: session {id}: {} frames, closed loop", n + 1);
    Ok(ClosedLoopOutcome {
        frames: n + 1,
        rms_tracking: (sq / counted.max(1) as f64).sqrt(),
        uncommanded,
    })
}

/// `POST path` with a JSON body over HTTP/1.1 (one request per connection), the JSON answer.
async fn post(host: &str, path: &str, key: Option<&str>, body: &Value) -> Result<Value, String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut tcp = tokio::net::TcpStream::connect(host)
        .await
        .map_err(|e| format!("{host}: {e}"))?;
    let body = body.to_string();
    let auth = key.map_or(String::new(), |k| format!("Authorization: Bearer {k}\r\n"));
    let req = format!(
        "POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n{auth}Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    tcp.write_all(req.as_bytes())
        .await
        .map_err(|e| e.to_string())?;
    let mut answer = Vec::new();
    tcp.read_to_end(&mut answer)
        .await
        .map_err(|e| e.to_string())?;
    let text = String::from_utf8_lossy(&answer);
    let (head, json) = text.split_once("\r\n\r\n").ok_or("not an HTTP answer")?;
    let status = head.split_whitespace().nth(1).unwrap_or("");
    if !status.starts_with('2') {
        return Err(format!("POST {path}: {status} {json}"));
    }
    serde_json::from_str(json).map_err(|e| format!("POST {path}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> DemoArgs {
        DemoArgs {
            url: "http://127.0.0.1:8080".into(),
            key: None,
            estimator: "ekf".into(),
            seed: 3,
            speed: 1.0,
            runs: 1,
            thrust_gain: 1.0,
            torque_gain: 1.0,
            dropout: 0.0,
            closed_loop: false,
        }
    }

    #[test]
    fn the_demo_tank_differs_from_the_model_as_asked_and_refuses_nonsense() {
        let sim = DemoArgs {
            thrust_gain: 0.93,
            torque_gain: 1.08,
            dropout: 0.15,
            ..args()
        }
        .scenario(2)
        .unwrap();
        assert_eq!((sim.mismatch.thrust, sim.mismatch.torque), (0.93, 1.08));
        assert_eq!((sim.ultrasound.dropout, sim.seed), (0.15, 5));
        // The frames report the nominal inputs while the tank is off: the same seed's
        // positions differ, the reported thrust does not.
        let (exact, _) = args().scenario(2).unwrap().run();
        let (off, _) = DemoArgs {
            thrust_gain: 0.93,
            ..args()
        }
        .scenario(2)
        .unwrap()
        .run();
        let last = exact.frames.len() - 1;
        assert_eq!(exact.frames[last].force, off.frames[last].force);
        assert_ne!(exact.frames[last].x, off.frames[last].x);
        for bad in [
            DemoArgs {
                thrust_gain: f64::NAN,
                ..args()
            },
            DemoArgs {
                torque_gain: 3.0,
                ..args()
            },
            DemoArgs {
                dropout: 1.0,
                ..args()
            },
        ] {
            assert!(bad.scenario(0).is_err());
        }
    }
}

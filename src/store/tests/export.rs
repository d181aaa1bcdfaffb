use super::{CFG, recs, store_with};
use crate::data::{RunHeader, UltrasoundRun};
use crate::ids::Seq;
use crate::store::*;

fn header() -> RunHeader {
    serde_json::from_str(
        r#"{"scenario": "circle_default", "m": 1.500658e-07, "i0": 1.3932358981666667e-14,
            "xv1": 1.3118e-06, "yv2": 4.5913e-06, "nv3": 1e-12,
            "friction": [2.7767e-09, 2.7767e-09, 6.94e-13], "friction_eps": [2e-05, 0.05],
            "noise": {"sigma": 5e-05}}"#,
    )
    .unwrap()
}

/// Values printed exactly by the CSV format (t to 1 µs, the rest to 10 significant digits).
fn exact(s: &str) -> f64 {
    s.parse().unwrap()
}

#[test]
fn csv_export_parses_back_identically() {
    let s = store_with("a", 0);
    let frames: Vec<FrameRecord> = (0..40u64)
        .map(|k| FrameRecord {
            seq: Seq(k),
            t: exact(&format!("{}e-6", 33_333 * k)),
            force: exact(&format!("{}e-12", 3000 + k)),
            torque: exact(&format!("-{}e-15", 900 + k)),
            x: (k % 7 != 3).then(|| exact(&format!("{}e-9", 3_600_000 + k))),
            y: (k % 5 != 2).then(|| exact(&format!("{}e-9", 1_700_000 - k))),
            vx: (k % 7 != 3).then(|| exact(&format!("{}e-7", 5000 + k))),
            vy: (k % 5 != 2).then_some(0.0),
            output: None,
        })
        .collect();
    s.append_frames("a", frames.clone()).wait().unwrap();
    let run = UltrasoundRun::parse(&s.export_csv("a", &header()).unwrap()).unwrap();
    assert_eq!(run.header, header());
    assert_eq!(run.frames.len(), 40);
    for (k, row) in run.frames.iter().enumerate() {
        let f = &frames[k];
        let next = frames.get(k + 1).unwrap_or(f); // F/τ: applied from this frame on
        assert_eq!(
            (row.t, row.x, row.y, row.vx, row.vy),
            (f.t, f.x, f.y, f.vx, f.vy),
            "{k}"
        );
        assert_eq!((row.force, row.torque), (next.force, next.torque), "{k}");
        assert!(row.truth.is_none());
    }
}

#[test]
fn csv_export_orders_late_frames_and_merges_split_axes() {
    let s = store_with("a", 0);
    let f = |seq: u64, t: f64, x: Option<f64>, y: Option<f64>, force| FrameRecord {
        seq: Seq(seq),
        t,
        force,
        torque: 0.0,
        x,
        y,
        vx: None,
        vy: None,
        output: None,
    };
    let frames = vec![
        f(0, 0.0, Some(1e-3), Some(2e-3), 1e-9),
        f(1, 0.5, Some(1.5e-3), None, 3e-9),
        f(2, 0.25, Some(1.25e-3), Some(2.25e-3), 2e-9), // late
        f(3, 0.5, None, Some(2.5e-3), 9e-9),            // the y of t = 0.5
    ];
    s.append_frames("a", frames).wait().unwrap();
    let run = UltrasoundRun::parse(&s.export_csv("a", &header()).unwrap()).unwrap();
    let rows: Vec<_> = run
        .frames
        .iter()
        .map(|r| (r.t, r.x, r.y, r.force))
        .collect();
    assert_eq!(
        rows,
        [
            (0.0, Some(1e-3), Some(2e-3), 2e-9),
            (0.25, Some(1.25e-3), Some(2.25e-3), 3e-9),
            (0.5, Some(1.5e-3), Some(2.5e-3), 3e-9),
        ]
    );
}

#[test]
fn ndjson_export_is_lossless() {
    let s = store_with("a", 12);
    let text = s.export_ndjson("a").unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 13);
    assert_eq!(lines[0]["type"], "session");
    let config: serde_json::Value = serde_json::from_str(CFG).unwrap();
    assert_eq!(lines[0]["config"], config);
    assert!(
        text.lines()
            .next()
            .unwrap()
            .contains(r#""note":"a \" b\\""#)
    );
    assert_eq!(lines[0]["frames"], 12);
    for (l, f) in lines[1..].iter().zip(recs(0..12)) {
        assert_eq!(l["type"], "frame");
        assert_eq!(l["seq"], f.seq.get());
        assert_eq!(l["t"].as_f64(), Some(f.t));
        assert_eq!(l["x"].as_f64(), f.x);
        assert_eq!(l["y"].as_f64(), f.y);
        assert_eq!(l["vy"].as_f64(), f.vy);
        match &f.output {
            None => assert!(l["output"].is_null()),
            Some(o) => {
                assert_eq!(l["output"]["state"][4].as_f64(), Some(o.state[4]));
                let reply = o
                    .reply_json
                    .as_deref()
                    .map(|r| serde_json::from_str(r).unwrap());
                assert_eq!(
                    l["output"]["reply"],
                    reply.unwrap_or(serde_json::Value::Null)
                );
            }
        }
    }
    assert!(matches!(
        s.export_ndjson("zz"),
        Err(StoreError::UnknownSession(_))
    ));
}

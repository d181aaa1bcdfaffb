//! Overload, stated and handled: a WebSocket frame whose answer would come later than
//! `overload_deadline_ms` is answered `overloaded` at once instead of queueing, and new
//! sessions are refused (503, `Retry-After`) while the service is past its budget.
//!
//! **Lateness** ([`StreamClock`]). When frames arrive faster than the server steps them, the
//! backlog waits in sockets (the client's, the kernel's), where the server cannot see it: a
//! frame is stepped as soon as it is read, so the time it waits after the read is nil. What
//! the server can see is the frame's own time `t` against the instant it reads it. Per stream,
//! `arrival − t` (server monotonic clock minus the stream's newest frame time) is a constant
//! plus the queueing delay for a client sending in real time; its minimum over the stream's
//! stepped frames estimates the constant, so `lateness = (arrival − t) − min(arrival − t)` is
//! the queueing delay wherever it happened (client, network, kernel, server). Properties:
//!
//! - A client sending faster than real time (a replay, a flood) is never late: `arrival − t`
//!   falls and the minimum follows it.
//! - Gaps in `t` (a lost swimmer, a paused acquisition resuming with real timestamps) change
//!   nothing: `t` and `arrival` jump together.
//! - `t` is the stream's newest time, not the frame's: a reading the client sends late on
//!   purpose (the robust wrapper's rewind window) is not a sign of a backlog.
//! - Only stepped frames move the minimum: a refused frame with an absurd `t` (or an
//!   `overloaded` one) cannot poison the stream's clock.
//! - The minimum may rise by [`DRIFT_ALLOWANCE`] (1 ms per second of stream) so that a client
//!   clock slower than the server's is not read as a growing backlog; a real backlog grows
//!   hundreds of times faster.
//! - A pause of the server (this VM stops for up to 100 ms) makes the frames read after it
//!   late by the pause: with the default deadline of 100 ms the longest pauses shed a frame
//!   or so per stream, and the minimum is unaffected (it only takes lower values).
//! - A `reset` restarts the clock (a client may restart `t` with it); so does a new stream.
//!
//! **Budget** ([`Budget`]). Once a second the monitor compares the frame counters of
//! `microswim_measurements_total`: the service is past its budget while, in the last second,
//! at least [`BUDGET_MIN_FRAMES`] frames and more than [`BUDGET_FRACTION`] of all frames were
//! answered `overloaded` (`microswim_overload_fraction`, `microswim_overload_active`). It
//! recovers at the first second below that. Nothing is added to the per-frame path for it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How fast the estimated offset between a stream's clock and the server's may rise, s per s
/// (1000 ppm: twenty times a poor crystal's drift, a few hundred times slower than a backlog
/// at 1.5 × the capacity grows).
pub const DRIFT_ALLOWANCE: f64 = 1e-3;

/// The share of a second's frames answered `overloaded` above which the service is past its
/// budget.
pub const BUDGET_FRACTION: f64 = 0.1;

/// The fewest `overloaded` answers in a second that put the service past its budget (one
/// stream's worth at 30 Hz): a single client that is itself late does not close the service
/// to new sessions.
pub const BUDGET_MIN_FRAMES: u64 = 30;

/// The budget's window, and how often the monitor runs.
pub const BUDGET_WINDOW: Duration = Duration::from_secs(1);

/// `Retry-After` of a session creation refused past the budget, s (one window).
pub const RETRY_AFTER_SECS: u32 = 1;

/// One stream's clock: the offset between its frames' times and the server's clock, from
/// which a frame's lateness is read.
///
/// Invariants: before the first committed frame, every frame's lateness is 0; afterwards
/// `offset` ≤ the `arrival − newest_t` of every committed frame plus the drift allowance
/// accrued since, so a lateness is never negative.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StreamClock {
    anchored: bool,
    /// Estimated `arrival − t` of a frame that waited nowhere, s.
    offset: f64,
    /// Newest frame time committed, s.
    newest_t: f64,
    /// Arrival of the last committed frame, s on the stream's own monotonic scale.
    last_arrival: f64,
}

impl StreamClock {
    /// A clock with no frame yet.
    pub const fn new() -> Self {
        StreamClock {
            anchored: false,
            offset: 0.0,
            newest_t: 0.0,
            last_arrival: 0.0,
        }
    }

    /// The offset in force for a frame read at `arrival`: the committed one plus the drift
    /// allowance accrued since the last committed frame.
    fn offset_at(&self, arrival: f64) -> f64 {
        self.offset + DRIFT_ALLOWANCE * (arrival - self.last_arrival).max(0.0)
    }

    /// How late, s (≥ 0), a frame (or batch) whose newest time is `t` is when read at
    /// `arrival` (s, any fixed origin of the server's monotonic clock). Changes nothing.
    pub fn lateness(&self, arrival: f64, t: f64) -> f64 {
        if !self.anchored {
            return 0.0;
        }
        let observed = arrival - self.newest_t.max(t);
        (observed - self.offset_at(arrival)).max(0.0)
    }

    /// Takes a stepped frame (or batch) into the clock.
    pub fn commit(&mut self, arrival: f64, t: f64) {
        if !self.anchored {
            *self = StreamClock {
                anchored: true,
                offset: arrival - t,
                newest_t: t,
                last_arrival: arrival,
            };
            return;
        }
        self.newest_t = self.newest_t.max(t);
        self.offset = self.offset_at(arrival).min(arrival - self.newest_t);
        self.last_arrival = arrival;
    }

    /// A pause of the stream: when nothing was waiting at the server for this stream
    /// (`idle_seen`: its socket was found empty after the last frame read, and the server's
    /// runtime was not behind, [`Budget::server_behind`]) and this frame is read more than
    /// `deadline` after the last one, the client paused; a pause is not a backlog, so the
    /// clock starts again at this frame. (A client that sent ahead of real time and then
    /// waited would otherwise read as late by the time it had got ahead.) A server that cannot
    /// keep up is behind, so its delays are never taken for a client's pause.
    pub fn note_pause(&mut self, arrival: f64, idle_seen: bool, deadline: f64) {
        if self.anchored && idle_seen && arrival - self.last_arrival > deadline {
            *self = StreamClock::new();
        }
    }

    /// Forgets everything (after a `reset`: the client may restart `t`).
    pub fn restart(&mut self) {
        *self = StreamClock::new();
    }
}

/// Whether the service is past its budget (read by `POST /v1/sessions`, written by the
/// monitor once a [`BUDGET_WINDOW`]).
#[derive(Debug, Default)]
pub struct Budget {
    past: AtomicBool,
    /// Recent scheduling lag of the server's runtime, µs: the largest lateness of a probe
    /// timer ([`LAG_PROBE`]) decayed by [`LAG_DECAY`] per probe (≈ 250 ms memory).
    lag_us: std::sync::atomic::AtomicU64,
}

/// Period of the scheduling-lag probe.
pub const LAG_PROBE: Duration = Duration::from_millis(10);

/// Decay of the recorded lag per probe (1/e after ≈ 25 probes, 250 ms).
pub const LAG_DECAY: f64 = 0.96;

/// One window of the budget: the fraction of frames answered `overloaded` and whether that is
/// past the budget.
pub fn judge(received: u64, overloaded: u64) -> (f64, bool) {
    let fraction = if received == 0 {
        0.0
    } else {
        overloaded as f64 / received as f64
    };
    (
        fraction,
        overloaded >= BUDGET_MIN_FRAMES && fraction > BUDGET_FRACTION,
    )
}

impl Budget {
    /// Records one probe's lateness (how much later than asked its timer woke it).
    pub fn record_lag(&self, lag: Duration) {
        let new = lag.as_micros().min(u128::from(u64::MAX)) as u64;
        let _ = self
            .lag_us
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |old| {
                Some(new.max((old as f64 * LAG_DECAY) as u64))
            });
    }

    /// True when the server's runtime is behind: its probe timer woke more than a quarter of
    /// `deadline` late recently. An idle or merely busy server wakes it within a millisecond or
    /// two; one that cannot keep up with its work wakes it late by its run queue.
    pub fn server_behind(&self, deadline: f64) -> bool {
        self.lag_us.load(Ordering::Acquire) as f64 * 1e-6 > deadline / 4.0
    }

    /// True while the last window was past the budget.
    pub fn is_past(&self) -> bool {
        self.past.load(Ordering::Acquire)
    }

    /// Closes a window in which `received` frames arrived, `overloaded` of them answered so;
    /// updates the gauges and logs the transitions.
    pub fn close_window(&self, received: u64, overloaded: u64, metrics: &crate::metrics::Metrics) {
        let (fraction, past) = judge(received, overloaded);
        metrics.overload_fraction.set(fraction);
        metrics.overload_active.set(i64::from(past));
        let was = self.past.swap(past, Ordering::AcqRel);
        if past && !was {
            tracing::warn!(
                received,
                overloaded,
                fraction,
                "overloaded: frames are answered `overloaded`; new sessions are refused"
            );
        } else if was && !past {
            tracing::info!(received, overloaded, "overload over: new sessions accepted");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_real_time_stream_is_late_by_its_queueing_delay() {
        let mut c = StreamClock::new();
        assert_eq!(c.lateness(5.0, 0.0), 0.0);
        c.commit(5.0, 0.0);
        // On time (a constant 5 s offset), then 0.4 s of queueing.
        assert!(c.lateness(5.1, 0.1) < 1e-3);
        c.commit(5.1, 0.1);
        let late = c.lateness(5.6, 0.2);
        assert!((late - 0.4).abs() < 1e-3, "{late}");
        // Not committed (answered overloaded): the clock is unchanged.
        assert!((c.lateness(5.6, 0.2) - late).abs() < 1e-12);
    }

    #[test]
    fn floods_gaps_late_readings_and_resets_are_not_late() {
        let mut c = StreamClock::new();
        c.commit(0.0, 0.0);
        // Faster than real time: 100 frames of 1/30 s in 10 ms.
        for k in 1..=100 {
            let (a, t) = (k as f64 * 1e-4, k as f64 / 30.0);
            assert_eq!(c.lateness(a, t), 0.0);
            c.commit(a, t);
        }
        // Then real time again from there, after a 2 s gap in both t and arrival.
        let (a0, t0) = (0.01, 100.0 / 30.0);
        assert!(c.lateness(a0 + 2.0, t0 + 2.0) < 3e-3);
        c.commit(a0 + 2.0, t0 + 2.0);
        // A reading sent late on purpose (older t) right after a newer one.
        assert!(c.lateness(a0 + 2.001, t0 + 1.8) < 3e-3);
        c.restart();
        assert_eq!(c.lateness(100.0, 0.0), 0.0);
    }

    #[test]
    fn a_client_ahead_of_real_time_that_pauses_is_not_late_but_a_stalled_server_is() {
        // 20 frames of 1/30 s sent in 20 ms, then a pause of 0.3 s, then the next frame.
        let mut c = StreamClock::new();
        for k in 0..20 {
            c.commit(k as f64 * 1e-3, k as f64 / 30.0);
        }
        let (arrival, t) = (0.32, 20.0 / 30.0);
        assert!(
            c.lateness(arrival, t) > 0.25,
            "without the pause rule it reads as late"
        );
        // The server had found the socket empty: a pause; the clock starts again.
        let mut paused = c;
        paused.note_pause(arrival, true, 0.1);
        assert_eq!(paused.lateness(arrival, t), 0.0);
        // The same gap with frames left in the socket (a stall of the server): still late.
        let mut stalled = c;
        stalled.note_pause(arrival, false, 0.1);
        assert_eq!(stalled, c);
        // A short gap is no pause, whatever the socket.
        let mut short = c;
        short.note_pause(0.05, true, 0.1);
        assert_eq!(short, c);
    }

    #[test]
    fn the_server_is_behind_while_its_probe_timer_wakes_late_and_recovers() {
        let b = Budget::default();
        assert!(!b.server_behind(0.1));
        b.record_lag(Duration::from_millis(1));
        assert!(
            !b.server_behind(0.1),
            "a busy server wakes within a millisecond or two"
        );
        b.record_lag(Duration::from_millis(60));
        assert!(b.server_behind(0.1));
        // Prompt probes decay it: after ≈ 250 ms of them the server is no longer behind.
        for _ in 0..25 {
            b.record_lag(Duration::from_micros(500));
        }
        assert!(!b.server_behind(0.1));
    }

    #[test]
    fn a_slow_client_clock_is_absorbed_by_the_drift_allowance() {
        let mut c = StreamClock::new();
        // The client's clock runs 500 ppm slow: after an hour, 1.8 s behind.
        for k in 0..=108_000 {
            let a = k as f64 / 30.0;
            let t = a * (1.0 - 5e-4);
            assert!(c.lateness(a, t) < 0.01, "frame {k}: {}", c.lateness(a, t));
            c.commit(a, t);
        }
    }

    #[test]
    fn the_budget_needs_a_share_and_a_count() {
        assert_eq!(judge(0, 0), (0.0, false));
        assert!(!judge(100, 20).1, "below the count");
        assert!(!judge(10_000, 500).1, "below the share");
        assert!(judge(10_000, 5_000).1);
        let m = crate::metrics::Metrics::new().unwrap();
        let b = Budget::default();
        b.close_window(1000, 600, &m);
        assert!(b.is_past());
        assert_eq!(m.overload_active.get(), 1);
        b.close_window(1000, 0, &m);
        assert!(!b.is_past());
        assert_eq!(m.overload_fraction.get(), 0.0);
    }
}

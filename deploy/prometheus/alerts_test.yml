# Unit tests for alerts.yml:  promtool test rules deploy/prometheus/alerts_test.yml
# Each test feeds synthetic series and states which alerts must (and must not) be firing.
rule_files:
  - alerts.yml

evaluation_interval: 1m

tests:
  # Instance a goes down at t=2m and stays down: pending at 2m, firing from 3m (for: 1m).
  # Instance b stays up and must never alert.
  - interval: 1m
    input_series:
      - series: 'up{job="microswim", instance="a:8080"}'
        values: '1 1 0 0 0 0 0'
      - series: 'up{job="microswim", instance="b:8080"}'
        values: '1 1 1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: MicroswimDown
        exp_alerts: []
      - eval_time: 5m
        alertname: MicroswimDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080 is down"
              description: "Prometheus cannot scrape a:8080 (job microswim) for over 1 minute: process dead, crash-looping, or /metrics not answering."
      - eval_time: 5m
        alertname: MicroswimTargetMissing
        exp_alerts: []

  # 5xx ratio: instance a serves 10 req/s OK + 1 req/s 500 (9.1% errors) -> fires after 5m.
  # Instance b serves 10 req/s OK + 0.05 req/s 503 (0.5% errors) -> must not fire.
  - interval: 1m
    input_series:
      - series: 'microswim_http_requests_total{job="microswim", instance="a:8080", method="GET", route="/v1/sessions", status="200"}'
        values: '0+600x20'
      - series: 'microswim_http_requests_total{job="microswim", instance="a:8080", method="POST", route="/v1/jobs", status="500"}'
        values: '0+60x20'
      - series: 'microswim_http_requests_total{job="microswim", instance="b:8080", method="GET", route="/v1/sessions", status="200"}'
        values: '0+600x20'
      - series: 'microswim_http_requests_total{job="microswim", instance="b:8080", method="GET", route="/v1/sessions", status="503"}'
        values: '0+3x20'
    alert_rule_test:
      - eval_time: 3m
        alertname: MicroswimHigh5xxRatio
        exp_alerts: []
      - eval_time: 15m
        alertname: MicroswimHigh5xxRatio
        exp_alerts:
          - exp_labels:
              severity: critical
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080: 9.091% of HTTP requests fail with 5xx"
              description: "More than 5% of requests answered 5xx for 5 minutes (only counted above 0.1 req/s). Check the logs and microswim_http_requests_total by route."

  # Estimator step latency: sdc steps mostly take 10-25 ms (p99 ~25 ms, fires);
  # ekf steps all finish under 1 ms (must not fire).
  - interval: 1m
    input_series:
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="sdc", le="0.001"}'
        values: '0+0x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="sdc", le="0.005"}'
        values: '0+100x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="sdc", le="0.01"}'
        values: '0+200x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="sdc", le="0.025"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="sdc", le="+Inf"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="ekf", le="0.001"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="ekf", le="0.005"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="ekf", le="0.01"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="ekf", le="0.025"}'
        values: '0+1000x20'
      - series: 'microswim_estimator_step_duration_seconds_bucket{job="microswim", instance="a:8080", kind="ekf", le="+Inf"}'
        values: '0+1000x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: MicroswimEstimatorStepSlow
        exp_alerts: []
      - eval_time: 15m
        alertname: MicroswimEstimatorStepSlow
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
              kind: sdc
            exp_annotations:
              summary: "microswim a:8080: sdc estimator step p99 is 24.81ms"
              description: "The 99th percentile of one sdc step exceeded 10 ms for 10 minutes; the estimator cannot keep up with a 100 Hz measurement stream. Check CPU throttling (limit 2 CPU) and the number of active sessions."

  # CARE: 100 ok + 20 fallback per minute (16.7% fallback) -> fallback alert fires after 15m;
  # no failed solves -> the failure alert must not fire.
  - interval: 1m
    input_series:
      - series: 'microswim_care_solves_total{job="microswim", instance="a:8080", outcome="ok"}'
        values: '0+100x40'
      - series: 'microswim_care_solves_total{job="microswim", instance="a:8080", outcome="fallback"}'
        values: '0+20x40'
      - series: 'microswim_care_solves_total{job="microswim", instance="a:8080", outcome="failed"}'
        values: '0+0x40'
    alert_rule_test:
      - eval_time: 30m
        alertname: MicroswimCareFallbackHigh
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080: 16.67% of CARE solves use the fallback"
              description: "More than 10% of CARE solves needed the fallback path for 15 minutes: the state-dependent model is badly conditioned for the current trajectories (estimate quality is degraded)."
      - eval_time: 30m
        alertname: MicroswimCareSolveFailures
        exp_alerts: []

  # Session cap. a: gauge microswim_sessions_max=4096, 4000 active (97.7%) -> fires.
  # b: no gauge, 950 active > 0.9 * 1024 (fallback constant) -> fires.
  # c: no gauge, 100 active -> quiet.  d: gauge 4096, 1000 active (24%) -> quiet, although
  # 1000 is above the fallback constant: the gauge wins when present.
  - interval: 1m
    input_series:
      - series: 'microswim_sessions_active{job="microswim", instance="a:8080"}'
        values: '4000x10'
      - series: 'microswim_sessions_max{job="microswim", instance="a:8080"}'
        values: '4096x10'
      - series: 'microswim_sessions_active{job="microswim", instance="b:8080"}'
        values: '950x10'
      - series: 'microswim_sessions_active{job="microswim", instance="c:8080"}'
        values: '100x10'
      - series: 'microswim_sessions_active{job="microswim", instance="d:8080"}'
        values: '1000x10'
      - series: 'microswim_sessions_max{job="microswim", instance="d:8080"}'
        values: '4096x10'
    alert_rule_test:
      - eval_time: 10m
        alertname: MicroswimSessionsNearCap
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080 is near its session cap"
              description: "4k active sessions, above 90% of max_sessions for 5 minutes; new sessions will soon be rejected. Raise max_sessions together with the memory limit."
          - exp_labels:
              severity: warning
              job: microswim
              instance: b:8080
            exp_annotations:
              summary: "microswim b:8080 is near its session cap"
              description: "950 active sessions, above 90% of max_sessions for 5 minutes; new sessions will soon be rejected. Raise max_sessions together with the memory limit."

  # WebSocket drops: 30/min (0.5/s) stays under the 1/s threshold -> quiet;
  # then a burst of 300/min (5/s) for 15 minutes -> fires.
  # Estimator resets: 1 per minute with reason=nonfinite -> 15 in 15 min > 5 -> fires.
  - interval: 1m
    input_series:
      - series: 'microswim_ws_messages_dropped_total{job="microswim", instance="a:8080"}'
        values: '0+30x20 600+300x20'
      - series: 'microswim_estimator_resets_total{job="microswim", instance="a:8080", reason="nonfinite"}'
        values: '0+1x40'
    alert_rule_test:
      - eval_time: 20m
        alertname: MicroswimWsMessagesDropped
        exp_alerts: []
      - eval_time: 40m
        alertname: MicroswimWsMessagesDropped
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080 drops 5 WebSocket messages/s"
              description: "WebSocket send queues (ws_queue_depth) overflow for 10 minutes: clients read too slowly or the network to them is congested. Clients see gaps in the estimate stream."
      - eval_time: 30m
        alertname: MicroswimEstimatorResets
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
              reason: nonfinite
            exp_annotations:
              summary: "microswim a:8080: 15 estimator resets (nonfinite) in 15 min"
              description: "Estimators are being reset repeatedly (reason nonfinite): filters are diverging or inputs are invalid."

  - interval: 1m
    input_series:
      - series: 'microswim_store_write_failures_total{job="microswim", instance="a:8080"}'
        values: '0x10 3 3 3 3 3 3 3 3 3 3'
      - series: 'microswim_watchdog_trips_total{job="microswim", instance="a:8080"}'
        values: '0x10 1 2 3 4 5 6 7 8 9 10'
      - series: 'microswim_store_flush_failures_total{job="microswim", instance="a:8080"}'
        values: '0x10 1+1x30'
    alert_rule_test:
      - eval_time: 9m
        alertname: MicroswimStoreWriteFailures
        exp_alerts: []
      - eval_time: 12m
        alertname: MicroswimStoreWriteFailures
        exp_alerts:
          - exp_labels:
              severity: critical
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080: 3 store writes failed in 5 min"
              description: "The SQLite store refused writes (disk full, I/O error, permissions on /var/lib/microswim): frames are answered 503 and not fused until the store accepts them again. Check the PVC's free space and the logs."
      - eval_time: 12m
        alertname: MicroswimWatchdogTrips
        exp_alerts: []
      - eval_time: 15m
        alertname: MicroswimStoreFlushFailing
        exp_alerts: []
      - eval_time: 25m
        alertname: MicroswimStoreFlushFailing
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080: logged frames have not reached the database for 10 min"
              description: "The store cannot move frames from its frame log (microswim.db-frames-*) into SQLite (disk full, I/O error). Acknowledged frames are safe in the log, but it grows (microswim_store_log_pending_frames) and reads of recordings fail until a flush succeeds. Check the PVC's free space and the logs."
      - eval_time: 20m
        alertname: MicroswimWatchdogTrips
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080: the safety watchdog zeroed 10 controller commands in 10 min"
              description: "Controlled sessions stopped receiving frames for longer than their watchdog_secs, so their commands went to all tubes off: the imaging PC or its network stalls."

  # Overload: instance a is past its budget from 2m on and stays so -> fires 5m after the
  # 5-minute average passes one half; instance b is past it in one scrape of 12 (a VM pause)
  # and must not fire.
  - interval: 1m
    input_series:
      - series: 'microswim_overload_active{job="microswim", instance="a:8080"}'
        values: '0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
      - series: 'microswim_overload_active{job="microswim", instance="b:8080"}'
        values: '0 0 0 1 0 0 0 0 0 0 0 0 0 0 0 0'
    alert_rule_test:
      - eval_time: 4m
        alertname: MicroswimOverloaded
        exp_alerts: []
      - eval_time: 15m
        alertname: MicroswimOverloaded
        exp_alerts:
          - exp_labels:
              severity: warning
              job: microswim
              instance: a:8080
            exp_annotations:
              summary: "microswim a:8080 was past its overload budget 100% of the last 5 min"
              description: "More than 10 % of the frames are answered overloaded (not stepped: read later than overload_deadline_ms) most of the time for 10 minutes, and new sessions get 503: the frames offered exceed what the service steps. Add capacity or move sessions (microswim_overload_fraction)."

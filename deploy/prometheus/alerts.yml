# Alert rules for microswim. Thresholds are starting points; tune them against real traffic.
# Every alert is explained in deploy/README.md ("Alerts").
#
#   promtool check rules deploy/prometheus/alerts.yml
#   promtool test rules deploy/prometheus/alerts_test.yml
groups:
  - name: microswim.availability
    rules:
      - alert: MicroswimDown
        expr: up{job="microswim"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "microswim {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape {{ $labels.instance }} (job {{ $labels.job }}) for over 1 minute: process dead, crash-looping, or /metrics not answering."

      - alert: MicroswimTargetMissing
        expr: absent(up{job="microswim"})
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No microswim scrape target"
          description: "Prometheus has no target with job=\"microswim\" for 5 minutes: the Deployment is scaled to 0, the pod lost its scrape annotations, or service discovery is broken."

      - alert: MicroswimHigh5xxRatio
        expr: |
          (
            sum by (job, instance) (rate(microswim_http_requests_total{status=~"5.."}[5m]))
            /
            sum by (job, instance) (rate(microswim_http_requests_total[5m]))
          ) > 0.05
          and
          sum by (job, instance) (rate(microswim_http_requests_total[5m])) > 0.1
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanizePercentage }} of HTTP requests fail with 5xx"
          description: "More than 5% of requests answered 5xx for 5 minutes (only counted above 0.1 req/s). Check the logs and microswim_http_requests_total by route."

  - name: microswim.estimator
    rules:
      - alert: MicroswimEstimatorStepSlow
        expr: |
          histogram_quantile(0.99,
            sum by (job, instance, kind, le) (rate(microswim_estimator_step_duration_seconds_bucket[5m]))
          ) > 0.010
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $labels.kind }} estimator step p99 is {{ $value | humanizeDuration }}"
          description: "The 99th percentile of one {{ $labels.kind }} step exceeded 10 ms for 10 minutes; the estimator cannot keep up with a 100 Hz measurement stream. Check CPU throttling (limit 2 CPU) and the number of active sessions."

      - alert: MicroswimCareSolveFailures
        expr: |
          (
            sum by (job, instance) (rate(microswim_care_solves_total{outcome="failed"}[10m]))
            /
            sum by (job, instance) (rate(microswim_care_solves_total[10m]))
          ) > 0.01
        for: 10m
        labels:
          severity: critical
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanizePercentage }} of CARE solves fail"
          description: "More than 1% of continuous algebraic Riccati equation solves failed outright (no fallback gain) for 10 minutes. Affected sessions get no SDC gain update."

      - alert: MicroswimCareFallbackHigh
        expr: |
          (
            sum by (job, instance) (rate(microswim_care_solves_total{outcome="fallback"}[15m]))
            /
            sum by (job, instance) (rate(microswim_care_solves_total[15m]))
          ) > 0.10
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanizePercentage }} of CARE solves use the fallback"
          description: "More than 10% of CARE solves needed the fallback path for 15 minutes: the state-dependent model is badly conditioned for the current trajectories (estimate quality is degraded)."

      - alert: MicroswimEstimatorResets
        expr: sum by (job, instance, reason) (increase(microswim_estimator_resets_total[15m])) > 5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanize }} estimator resets ({{ $labels.reason }}) in 15 min"
          description: "Estimators are being reset repeatedly (reason {{ $labels.reason }}): filters are diverging or inputs are invalid."

      - alert: MicroswimMeasurementsRejected
        expr: |
          (
            sum by (job, instance) (rate(microswim_measurements_total{outcome=~"gated|rejected"}[10m]))
            /
            sum by (job, instance) (rate(microswim_measurements_total{outcome!="overloaded"}[10m]))
          ) > 0.25
          and
          sum by (job, instance) (rate(microswim_measurements_total{outcome!="overloaded"}[10m])) > 0.5
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanizePercentage }} of measurements gated or rejected"
          description: "More than a quarter of the ultrasound measurements fail the innovation gate or validation for 10 minutes: the filters have lost track (divergence) or the tracker sends bad data."

      - alert: MicroswimNisInconsistent
        expr: |
          (
            sum by (job, instance) (rate(microswim_nis_sum[15m]))
            /
            sum by (job, instance) (rate(microswim_nis_count[15m]))
          ) > 10
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: mean NIS {{ $value | humanize }}"
          description: "The mean normalised innovation squared should be about the measurement dimension (2-3). A mean above 10 for 15 minutes means the filters are overconfident (noise covariances too small) or diverging."

  - name: microswim.capacity
    rules:
      # Prefer the gauge microswim_sessions_max (if the service exports max_sessions); without it,
      # fall back to the max_sessions = 1024 of deploy/k8s/configmap.yaml (keep in sync).
      - alert: MicroswimSessionsNearCap
        expr: |
          (microswim_sessions_active > on (job, instance) (0.9 * microswim_sessions_max))
          or
          (microswim_sessions_active > 0.9 * 1024 unless on (job, instance) microswim_sessions_max)
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} is near its session cap"
          description: "{{ $value | humanize }} active sessions, above 90% of max_sessions for 5 minutes; new sessions will soon be rejected. Raise max_sessions together with the memory limit."

      - alert: MicroswimSessionsRejected
        expr: sum by (job, instance) (increase(microswim_sessions_rejected_total[5m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} rejected {{ $value | humanize }} new sessions in 5 min"
          description: "POST /v1/sessions is refused because max_sessions is reached."

      - alert: MicroswimOverloaded
        expr: avg by (job, instance) (avg_over_time(microswim_overload_active[5m])) > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} was past its overload budget {{ $value | humanizePercentage }} of the last 5 min"
          description: "More than 10 % of the frames are answered overloaded (not stepped: read later than overload_deadline_ms) most of the time for 10 minutes, and new sessions get 503: the frames offered exceed what the service steps. Add capacity or move sessions (microswim_overload_fraction)."

      - alert: MicroswimWsMessagesDropped
        expr: sum by (job, instance) (rate(microswim_ws_messages_dropped_total[5m])) > 1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} drops {{ $value | humanize }} WebSocket messages/s"
          description: "WebSocket send queues (ws_queue_depth) overflow for 10 minutes: clients read too slowly or the network to them is congested. Clients see gaps in the estimate stream."

      - alert: MicroswimJobsFailing
        expr: sum by (job, instance) (increase(microswim_jobs_total{state="failed"}[30m])) > 2
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanize }} background jobs failed in 30 min"
          description: "Jobs submitted to /v1/jobs are failing; see GET /v1/jobs/{id} and the logs."

      - alert: MicroswimMemoryNearLimit
        expr: process_resident_memory_bytes{job="microswim"} > 0.9 * 512 * 1024 * 1024
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} uses {{ $value | humanize1024 }}B of memory"
          description: "Resident memory is above 90% of the 512 MiB container limit for 10 minutes; the pod risks an OOM kill (sessions are rebuilt from the store on restart; requests in flight fail)."

      - alert: MicroswimFileDescriptorsNearLimit
        expr: process_open_fds{job="microswim"} / process_max_fds{job="microswim"} > 0.8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }} uses {{ $value | humanizePercentage }} of its file descriptors"
          description: "Each WebSocket and HTTP connection holds a descriptor; at the limit new connections fail. Raise the nofile ulimit."

  - name: microswim.durability
    rules:
      - alert: MicroswimStoreWriteFailures
        expr: sum by (job, instance) (increase(microswim_store_write_failures_total[5m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "microswim {{ $labels.instance }}: {{ $value | humanize }} store writes failed in 5 min"
          description: "The SQLite store refused writes (disk full, I/O error, permissions on /var/lib/microswim): frames are answered 503 and not fused until the store accepts them again. Check the PVC's free space and the logs."

      - alert: MicroswimStoreFlushFailing
        expr: sum by (job, instance) (increase(microswim_store_flush_failures_total[5m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: logged frames have not reached the database for 10 min"
          description: "The store cannot move frames from its frame log (microswim.db-frames-*) into SQLite (disk full, I/O error). Acknowledged frames are safe in the log, but it grows (microswim_store_log_pending_frames) and reads of recordings fail until a flush succeeds. Check the PVC's free space and the logs."

      - alert: MicroswimWatchdogTrips
        expr: sum by (job, instance) (increase(microswim_watchdog_trips_total[10m])) > 3
        labels:
          severity: warning
        annotations:
          summary: "microswim {{ $labels.instance }}: the safety watchdog zeroed {{ $value | humanize }} controller commands in 10 min"
          description: "Controlled sessions stopped receiving frames for longer than their watchdog_secs, so their commands went to all tubes off: the imaging PC or its network stalls."

# Service configuration, mounted at /etc/microswim/config.toml (MICROSWIM_CONFIG points at it).
# Keys are documented in deploy/config.example.toml (.ci/lint-deploy.sh checks that every key here
# exists there). listen, db_path and log_format are set by environment variables in the image and
# the Deployment (env overrides the file), so they are not repeated here.
# This is a plain ConfigMap (not a kustomize generator) so the files validate on their own; after
# changing it run `kubectl -n microswim rollout restart deployment/microswim`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: microswim-config
  labels:
    app.kubernetes.io/name: microswim
data:
  config.toml: |
    # Sized for the Deployment's 512 MiB memory limit (see deploy/README.md).
    # Keep in sync with the MicroswimSessionsNearCap fallback in deploy/prometheus/alerts.yml.
    max_sessions = 1024
    session_ttl_secs = 900
    max_ws_message_bytes = 8192
    ws_queue_depth = 64
    ws_ping_interval_secs = 15
    request_timeout_secs = 30
    # terminationGracePeriodSeconds (30) leaves 20 s of margin above this.
    shutdown_grace_secs = 10
    job_concurrency = 1
    job_queue_depth = 8
    # The 1 GiB PVC holds about 36 session-hours of recordings (≈ 255 bytes per frame at 30 Hz,
    # docs/store.md): closed ones go after 30 days, or sooner, oldest first, once the recordings
    # hold 600 MB (room left for SQLite's page overhead, the WAL and the frame log).
    retention_max_age_secs = 2592000
    retention_max_bytes = 600000000
    retention_interval_secs = 60

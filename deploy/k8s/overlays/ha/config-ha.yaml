# The replicas' configuration (keys: deploy/config.example.toml). db_url and replica_id come from
# the environment (the Secret, the pod name).
apiVersion: v1
kind: ConfigMap
metadata:
  name: microswim-config
data:
  config.toml: |
    max_sessions = 1024
    session_ttl_secs = 900
    max_ws_message_bytes = 8192
    ws_queue_depth = 64
    ws_ping_interval_secs = 15
    request_timeout_secs = 30
    shutdown_grace_secs = 10
    # A dead replica's sessions move after at most lease_secs (renewed every quarter of it);
    # its running jobs are run again elsewhere once their heartbeat is that old.
    lease_secs = 2.0
    # Per replica; the shared queue admits job_concurrency + job_queue_depth jobs in all.
    job_concurrency = 1
    job_queue_depth = 8
    retention_max_age_secs = 2592000
    retention_interval_secs = 60

//! Service configuration: documented defaults ← TOML file ← environment ← command-line flags.
//!
//! Every key can be set in the file (`--config PATH` / `MICROSWIM_CONFIG`), as an environment
//! variable `MICROSWIM_<KEY>` (upper case, e.g. `MICROSWIM_MAX_SESSIONS=2048`) or as a flag of
//! `microswim serve` (`--max-sessions 2048`); later sources win. Environment values are read as
//! TOML values (`10`, `1.5`, `true`) and fall back to a string (`127.0.0.1:8080`, `json`).
//!
//! | key | default | meaning |
//! |---|---|---|
//! | `listen` | `127.0.0.1:8080` | HTTP + WebSocket listen address |
//! | `max_sessions` | 4096 | sessions held at once; `POST /v1/sessions` beyond it gets 503 |
//! | `session_ttl_secs` | 900 | a session untouched this long (and not streaming) is dropped |
//! | `max_ws_message_bytes` | 8192 | largest WebSocket message/frame; larger closes with 1009 |
//! | `ws_queue_depth` | 64 | replies buffered per WebSocket; beyond it replies are dropped and the client told |
//! | `ws_ping_interval_secs` | 15 | server ping period; no traffic for 3 periods closes with 1008 |
//! | `request_timeout_secs` | 30 | REST request timeout (503 problem) |
//! | `shutdown_grace_secs` | 10 | on SIGTERM: time for requests and sockets to finish |
//! | `log_format` | auto | `json` or `pretty`; auto = pretty on a terminal, else json |
//! | `max_batch_frames` | 1024 | frames per batch (REST and WebSocket); the body limit follows from it |
//! | `db_path` | `microswim.db` | the durable store (SQLite file, created if missing): sessions, every accepted frame, events; sessions survive restarts. Empty (`""`) runs without a store: memory only, nothing survives |
//! | `db_url` | unset | a PostgreSQL store instead of the SQLite file (`postgres://user:password@host:5432/db`, shared by replicas); its migrations run at start; `db_path` is then not used |
//! | `replica_id` | `hostname:port` | this replica's name in the PostgreSQL store's session leases; unique among running replicas (the default is: the pod name in Kubernetes) |
//! | `lease_secs` | 2 | PostgreSQL store: how long a replica's lease of a session lasts unrenewed (renewed every quarter of it while the session is used); a dead replica's sessions move after at most this long |
//! | `db_synchronous` | `normal` | `normal`: a committed frame survives `kill -9` and crashes of the process; `full`: also power loss (fsync per group commit) |
//! | `job_concurrency` | 1 | tuning jobs running at the same time (`/v1/jobs`) |
//! | `job_queue_depth` | 8 | tuning jobs waiting beyond the running ones (429 past it) |
//! | `auth` | `auto` | `required`: every `/v1` request needs `Authorization: Bearer <API key>`; `off`: open (every caller an admin of tenant `default`); `auto`: `required`, except open (and said so in the log) on a loopback address with no keys; with no keys on another address the service refuses to start |
//! | `bootstrap_key_file` | unset | a file holding one admin token (`msk_…`, e.g. a mounted Secret), accepted besides the store's keys; the environment variable `MICROSWIM_BOOTSTRAP_KEY` may hold the token itself |
//! | `metrics_listen` | unset | a second address serving only `GET /metrics`, open (for Prometheus inside the cluster); unset: `/metrics` on `listen`, admin-only when authentication is on |
//! | `tenant_max_sessions` | 1024 | live sessions per tenant (429 past it) |
//! | `tenant_max_jobs` | 4 | queued and running jobs per tenant (429 past it) |
//! | `tenant_requests_per_sec` | 2000 | REST requests per tenant and second, bursts of twice that (429 with `Retry-After` past it; WebSocket messages are not counted) |
//! | `auth_failures_per_min` | 30 | failed authentications per client address and minute before it is answered 429 |
//! | `retention_max_age_secs` | unset | closed recordings (sessions deleted or expired) older than this are deleted from the store; unset: kept |
//! | `retention_max_bytes` | unset | while the recordings hold more than this many bytes, the oldest closed ones are deleted (live sessions' never); unset: no limit |
//! | `retention_interval_secs` | 60 | how often the retention policy runs |
//! | `max_simulations` | 16 | sessions the server feeds from a virtual swimmer at once (`POST /v1/sessions/{id}/simulation`, 503 past it; 0: none) |
//! | `overload_deadline_ms` | 100 | a WebSocket frame read later than this behind its stream's clock is answered `overloaded` at once, not stepped (3 frame periods at 30 Hz; docs/api.md#overload); past the budget new sessions get 503. `0` turns shedding off |

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub use crate::auth::AuthMode;

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// One JSON object per line (for collectors).
    Json,
    /// Human-readable, multi-line.
    Pretty,
}

/// The service settings (see the module docs for every key and its default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Listen address.
    pub listen: SocketAddr,
    /// Largest number of live sessions.
    pub max_sessions: usize,
    /// Idle time after which a session expires, s.
    pub session_ttl_secs: f64,
    /// Largest WebSocket message and frame, bytes.
    pub max_ws_message_bytes: usize,
    /// Outbound WebSocket queue depth, messages.
    pub ws_queue_depth: usize,
    /// Server ping interval, s.
    pub ws_ping_interval_secs: f64,
    /// REST request timeout, s.
    pub request_timeout_secs: f64,
    /// Graceful shutdown budget, s.
    pub shutdown_grace_secs: f64,
    /// Log format; `None` = pretty on a terminal, JSON otherwise.
    pub log_format: Option<LogFormat>,
    /// Largest batch, frames.
    pub max_batch_frames: usize,
    /// Simulated feeds running at once.
    pub max_simulations: usize,
    /// Path of the durable store; `None` or empty: no store (memory only).
    pub db_path: Option<PathBuf>,
    /// PostgreSQL store URL; when set (non-empty) it is the store and `db_path` is not used.
    pub db_url: Option<String>,
    /// This replica's name in session leases (unset: `hostname:port`).
    pub replica_id: Option<String>,
    /// Length of a session lease (PostgreSQL store), s.
    pub lease_secs: f64,
    /// Durability of the store's commits.
    pub db_synchronous: crate::store::Synchronous,
    /// Tuning jobs running at the same time (at least 1).
    pub job_concurrency: usize,
    /// Tuning jobs waiting beyond the running ones; a submission past it gets 429.
    pub job_queue_depth: usize,
    /// Authentication.
    pub auth: AuthMode,
    /// File holding a bootstrap admin token.
    pub bootstrap_key_file: Option<PathBuf>,
    /// Separate open address for `/metrics`.
    pub metrics_listen: Option<SocketAddr>,
    /// Live sessions per tenant.
    pub tenant_max_sessions: usize,
    /// Queued and running jobs per tenant.
    pub tenant_max_jobs: usize,
    /// REST requests per tenant and second (bursts of twice that).
    pub tenant_requests_per_sec: f64,
    /// Failed authentications per client address and minute.
    pub auth_failures_per_min: f64,
    /// Closed recordings older than this are deleted, s (unset: kept).
    pub retention_max_age_secs: Option<f64>,
    /// Largest total of recordings, bytes, kept by deleting the oldest closed ones (unset: no
    /// limit).
    pub retention_max_bytes: Option<u64>,
    /// Period of the retention policy, s.
    pub retention_interval_secs: f64,
    /// Overload deadline, ms: a WebSocket frame whose lateness (see
    /// [`crate::api::overload::StreamClock`]) exceeds it is answered `overloaded` without a
    /// step. 0: off (every frame is stepped, however late). Validated: 0 or in
    /// [[`MIN_OVERLOAD_DEADLINE_MS`], [`MAX_OVERLOAD_DEADLINE_MS`]].
    pub overload_deadline_ms: f64,
    /// The bootstrap admin token, from `MICROSWIM_BOOTSTRAP_KEY` or `bootstrap_key_file`
    /// (never from a flag or the file itself, never serialised; its `Debug` hides the secret).
    #[serde(skip)]
    pub bootstrap_key: Option<crate::auth::ApiToken>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            max_sessions: 4096,
            session_ttl_secs: 900.0,
            max_ws_message_bytes: 8192,
            ws_queue_depth: 64,
            ws_ping_interval_secs: 15.0,
            request_timeout_secs: 30.0,
            shutdown_grace_secs: 10.0,
            log_format: None,
            max_batch_frames: 1024,
            max_simulations: 16,
            db_path: Some(PathBuf::from("microswim.db")),
            db_url: None,
            replica_id: None,
            lease_secs: 2.0,
            db_synchronous: crate::store::Synchronous::Normal,
            job_concurrency: 1,
            job_queue_depth: 8,
            auth: AuthMode::Auto,
            bootstrap_key_file: None,
            metrics_listen: None,
            tenant_max_sessions: 1024,
            tenant_max_jobs: 4,
            tenant_requests_per_sec: 2000.0,
            auth_failures_per_min: 30.0,
            retention_max_age_secs: None,
            retention_max_bytes: None,
            retention_interval_secs: 60.0,
            overload_deadline_ms: 100.0,
            bootstrap_key: None,
        }
    }
}

/// Every configuration key, in documentation order.
pub const KEYS: [&str; 29] = [
    "listen",
    "max_sessions",
    "session_ttl_secs",
    "max_ws_message_bytes",
    "ws_queue_depth",
    "ws_ping_interval_secs",
    "request_timeout_secs",
    "shutdown_grace_secs",
    "log_format",
    "max_batch_frames",
    "db_path",
    "db_url",
    "replica_id",
    "lease_secs",
    "db_synchronous",
    "job_concurrency",
    "job_queue_depth",
    "auth",
    "bootstrap_key_file",
    "metrics_listen",
    "tenant_max_sessions",
    "tenant_max_jobs",
    "tenant_requests_per_sec",
    "auth_failures_per_min",
    "retention_max_age_secs",
    "retention_max_bytes",
    "retention_interval_secs",
    "max_simulations",
    "overload_deadline_ms",
];

/// Smallest non-zero `overload_deadline_ms`: below it a scheduling hiccup alone sheds frames.
pub const MIN_OVERLOAD_DEADLINE_MS: f64 = 1.0;
/// Largest `overload_deadline_ms` (10 minutes; beyond that, turn shedding off with 0).
pub const MAX_OVERLOAD_DEADLINE_MS: f64 = 600_000.0;

/// Prefix of the environment variables.
pub const ENV_PREFIX: &str = "MICROSWIM_";

/// A configuration problem, naming where the bad value came from.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read or parsed.
    #[error("config file {path}: {message}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// An environment variable holds a bad value.
    #[error("environment variable {var}: {message}")]
    Env {
        /// The variable.
        var: String,
        /// What went wrong.
        message: String,
    },
    /// A command-line flag holds a bad value.
    #[error("flag --{flag}: {message}")]
    Flag {
        /// The flag (key with `-` for `_`).
        flag: String,
        /// What went wrong.
        message: String,
    },
    /// A value is out of range.
    #[error("{key}: {message}")]
    Invalid {
        /// The key.
        key: &'static str,
        /// What is wrong.
        message: String,
    },
}

impl ServiceConfig {
    /// Loads defaults ← `file` ← environment (through `env`) ← `flags` (a table of key →
    /// value, e.g. from clap), then validates.
    pub fn load(
        file: Option<&Path>,
        env: &dyn Fn(&str) -> Option<String>,
        flags: &toml::Table,
    ) -> Result<Self, ConfigError> {
        let mut table = match file {
            None => toml::Table::new(),
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?;
                let t: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::File {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?;
                Self::from_table(&t).map_err(|message| ConfigError::File {
                    path: path.to_path_buf(),
                    message,
                })?;
                t
            }
        };
        for key in KEYS {
            let var = format!("{ENV_PREFIX}{}", key.to_ascii_uppercase());
            if let Some(raw) = env(&var) {
                table.insert(key.to_string(), env_value(&raw));
                Self::from_table(&table).map_err(|message| ConfigError::Env {
                    var: var.clone(),
                    message,
                })?;
            }
        }
        for (key, value) in flags {
            table.insert(key.clone(), value.clone());
            Self::from_table(&table).map_err(|message| ConfigError::Flag {
                flag: key.replace('_', "-"),
                message,
            })?;
        }
        let mut cfg = Self::from_table(&table).map_err(|message| ConfigError::Invalid {
            key: "config",
            message,
        })?;
        cfg.validate()?;
        cfg.bootstrap_key = bootstrap_key(env, cfg.bootstrap_key_file.as_deref())?;
        Ok(cfg)
    }

    fn from_table(t: &toml::Table) -> Result<Self, String> {
        ServiceConfig::deserialize(toml::Value::Table(t.clone())).map_err(|e| e.to_string())
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("session_ttl_secs", self.session_ttl_secs),
            ("ws_ping_interval_secs", self.ws_ping_interval_secs),
            ("request_timeout_secs", self.request_timeout_secs),
            ("shutdown_grace_secs", self.shutdown_grace_secs),
            ("retention_interval_secs", self.retention_interval_secs),
            ("lease_secs", self.lease_secs),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0 && v < 1e9) {
                return Err(ConfigError::Invalid {
                    key,
                    message: format!("must be a positive number of seconds (got {v})"),
                });
            }
        }
        for (key, v) in [
            ("tenant_requests_per_sec", self.tenant_requests_per_sec),
            ("auth_failures_per_min", self.auth_failures_per_min),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1e9) {
                return Err(ConfigError::Invalid {
                    key,
                    message: format!("must be a positive rate (got {v})"),
                });
            }
        }
        if let Some(v) = self.retention_max_age_secs
            && !(0.0..1e12).contains(&v)
        {
            return Err(ConfigError::Invalid {
                key: "retention_max_age_secs",
                message: format!("must be a non-negative number of seconds (got {v})"),
            });
        }
        let at_least = [
            ("max_sessions", self.max_sessions, 1),
            ("max_ws_message_bytes", self.max_ws_message_bytes, 256),
            ("ws_queue_depth", self.ws_queue_depth, 1),
            ("max_batch_frames", self.max_batch_frames, 1),
            ("job_concurrency", self.job_concurrency, 1),
            ("tenant_max_sessions", self.tenant_max_sessions, 1),
            ("tenant_max_jobs", self.tenant_max_jobs, 1),
        ];
        for (key, v, min) in at_least {
            if v < min {
                return Err(ConfigError::Invalid {
                    key,
                    message: format!("must be at least {min} (got {v})"),
                });
            }
        }
        let d = self.overload_deadline_ms;
        if !(d == 0.0 || (MIN_OVERLOAD_DEADLINE_MS..=MAX_OVERLOAD_DEADLINE_MS).contains(&d)) {
            return Err(ConfigError::Invalid {
                key: "overload_deadline_ms",
                message: format!(
                    "must be 0 (off) or between {MIN_OVERLOAD_DEADLINE_MS} and {MAX_OVERLOAD_DEADLINE_MS} milliseconds (got {d})"
                ),
            });
        }
        if let Some(id) = &self.replica_id {
            id.parse::<crate::ids::ReplicaId>()
                .map_err(|e| ConfigError::Invalid {
                    key: "replica_id",
                    message: e.to_string(),
                })?;
        }
        Ok(())
    }

    /// Who this process is in the PostgreSQL store's leases: `replica_id`, else
    /// `hostname:port` of `listen` (validated by [`ServiceConfig::validate`]).
    pub fn ownership(&self) -> crate::store::Ownership {
        crate::store::Ownership {
            replica: self
                .replica_id
                .as_deref()
                .and_then(|id| id.parse().ok())
                .unwrap_or_else(|| crate::ids::ReplicaId::default_for_port(self.listen.port())),
            lease: Duration::from_secs_f64(self.lease_secs),
        }
    }

    /// Where the store is: PostgreSQL when `db_url` is set, else the SQLite file, unless the
    /// service runs without one (`db_path` unset or empty).
    pub fn store_location(&self) -> Option<crate::store::StoreLocation> {
        use crate::store::StoreLocation;
        if let Some(url) = self.db_url.as_deref().filter(|u| !u.is_empty()) {
            return Some(StoreLocation::Postgres(url.to_string()));
        }
        self.db_path
            .as_deref()
            .filter(|p| !p.as_os_str().is_empty())
            .map(|p| StoreLocation::Sqlite(p.to_path_buf()))
    }

    /// What the store keeps of closed recordings.
    pub fn retention(&self) -> crate::store::RetentionPolicy {
        crate::store::RetentionPolicy {
            max_age_ms: self
                .retention_max_age_secs
                .map(|s| (s * 1e3).round() as i64),
            max_bytes: self.retention_max_bytes,
        }
    }

    /// Period of the retention policy.
    pub fn retention_interval(&self) -> Duration {
        Duration::from_secs_f64(self.retention_interval_secs)
    }

    /// The overload deadline, or `None` when shedding is off (`overload_deadline_ms = 0`).
    pub fn overload_deadline(&self) -> Option<Duration> {
        (self.overload_deadline_ms > 0.0)
            .then(|| Duration::from_secs_f64(self.overload_deadline_ms / 1e3))
    }

    /// Session TTL.
    pub fn session_ttl(&self) -> Duration {
        Duration::from_secs_f64(self.session_ttl_secs)
    }

    /// WebSocket ping interval.
    pub fn ws_ping_interval(&self) -> Duration {
        Duration::from_secs_f64(self.ws_ping_interval_secs)
    }

    /// REST timeout.
    pub fn request_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.request_timeout_secs)
    }

    /// Shutdown budget.
    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_secs)
    }

    /// Largest REST body, bytes: room for a full batch of frames with applied inputs
    /// (≈ 512 bytes each) plus 16 KiB.
    pub fn max_body_bytes(&self) -> usize {
        self.max_batch_frames
            .saturating_mul(512)
            .saturating_add(16 * 1024)
    }

    /// The log format to use, resolving "auto" with `stderr_is_tty`.
    pub fn resolved_log_format(&self, stderr_is_tty: bool) -> LogFormat {
        self.log_format.unwrap_or(if stderr_is_tty {
            LogFormat::Pretty
        } else {
            LogFormat::Json
        })
    }
}

/// The bootstrap admin token: `MICROSWIM_BOOTSTRAP_KEY`, else the first line of `file`.
/// Errors never quote the value.
fn bootstrap_key(
    env: &dyn Fn(&str) -> Option<String>,
    file: Option<&Path>,
) -> Result<Option<crate::auth::ApiToken>, ConfigError> {
    let var = format!("{ENV_PREFIX}BOOTSTRAP_KEY");
    if let Some(text) = env(&var).filter(|t| !t.trim().is_empty()) {
        return crate::auth::ApiToken::parse(&text)
            .map(Some)
            .map_err(|e| ConfigError::Env {
                var,
                message: e.to_string(),
            });
    }
    let Some(path) = file else {
        return Ok(None);
    };
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
        path: path.to_path_buf(),
        message: format!("bootstrap_key_file: {e}"),
    })?;
    crate::auth::ApiToken::parse(&text)
        .map(Some)
        .map_err(|e| ConfigError::File {
            path: path.to_path_buf(),
            message: format!("bootstrap_key_file: {e}"),
        })
}

/// An environment value as TOML (number, bool, array…) or else as a string.
fn env_value(raw: &str) -> toml::Value {
    format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_env(_: &str) -> Option<String> {
        None
    }

    #[test]
    fn defaults_are_documented_values() {
        let c = ServiceConfig::load(None, &no_env, &toml::Table::new()).unwrap();
        assert_eq!(c, ServiceConfig::default());
        assert_eq!(c.listen.to_string(), "127.0.0.1:8080");
        assert_eq!(c.max_body_bytes(), 1024 * 512 + 16 * 1024);
    }

    #[test]
    fn file_then_env_then_flags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(
            &path,
            "max_sessions = 10\nlog_format = \"json\"\nsession_ttl_secs = 5\ndb_path = \"x.db\"\n",
        )
        .unwrap();
        let env = |k: &str| match k {
            "MICROSWIM_MAX_SESSIONS" => Some("20".to_string()),
            "MICROSWIM_LISTEN" => Some("0.0.0.0:9000".to_string()),
            _ => None,
        };
        let mut flags = toml::Table::new();
        flags.insert("listen".into(), toml::Value::String("127.0.0.1:0".into()));
        let c = ServiceConfig::load(Some(&path), &env, &flags).unwrap();
        assert_eq!(c.max_sessions, 20);
        assert_eq!(c.listen.to_string(), "127.0.0.1:0");
        assert_eq!(c.session_ttl_secs, 5.0);
        assert_eq!(c.log_format, Some(LogFormat::Json));
        assert_eq!(c.db_path.as_deref(), Some(Path::new("x.db")));
    }

    /// The deploy files' configs must load (they are what operations ships).
    #[test]
    fn deploy_configs_load() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let example = root.join("deploy/config.example.toml");
        if !example.exists() {
            eprintln!("NOTE: no deploy/config.example.toml; skipped");
            return;
        }
        let c = ServiceConfig::load(Some(&example), &no_env, &toml::Table::new()).unwrap();
        assert_eq!(c.log_format, Some(LogFormat::Json));
        // Every key is documented there: set to its default, or as `# key = …` when unset.
        let text = std::fs::read_to_string(&example).unwrap();
        for key in KEYS {
            let documented = text.lines().any(|l| {
                let l = l.strip_prefix("# ").unwrap_or(l);
                l.starts_with(&format!("{key} = "))
            });
            assert!(documented, "{key} is not in deploy/config.example.toml");
        }
        let cm = std::fs::read_to_string(root.join("deploy/k8s/base/configmap.yaml")).unwrap();
        let body: String = cm
            .lines()
            .skip_while(|l| !l.trim_start().starts_with("config.toml: |"))
            .skip(1)
            .take_while(|l| l.starts_with("    ") || l.trim().is_empty())
            .map(|l| format!("{}\n", l.trim()))
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cm.toml");
        std::fs::write(&path, body).unwrap();
        let c = ServiceConfig::load(Some(&path), &no_env, &toml::Table::new()).unwrap();
        assert_eq!(c.max_sessions, 1024);
        assert_eq!(
            c.retention(),
            crate::store::RetentionPolicy {
                max_age_ms: Some(30 * 86_400_000),
                max_bytes: Some(600_000_000),
            }
        );
    }

    #[test]
    fn errors_name_their_source() {
        let env = |k: &str| (k == "MICROSWIM_WS_QUEUE_DEPTH").then(|| "lots".to_string());
        let e = ServiceConfig::load(None, &env, &toml::Table::new()).unwrap_err();
        assert!(matches!(&e, ConfigError::Env { var, .. } if var == "MICROSWIM_WS_QUEUE_DEPTH"));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, "max_sesions = 3\n").unwrap();
        let e = ServiceConfig::load(Some(&path), &no_env, &toml::Table::new()).unwrap_err();
        assert!(e.to_string().contains("max_sesions"), "{e}");
        let env = |k: &str| (k == "MICROSWIM_SESSION_TTL_SECS").then(|| "-1".to_string());
        let e = ServiceConfig::load(None, &env, &toml::Table::new()).unwrap_err();
        assert!(matches!(
            e,
            ConfigError::Invalid {
                key: "session_ttl_secs",
                ..
            }
        ));
    }
}

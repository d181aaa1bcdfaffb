//! The `microswim` command line: `serve` runs the estimation service, `healthcheck` probes
//! it (for container HEALTHCHECKs, where there is no curl); the offline subcommands
//! (`simulate`, `estimate`, `closed-loop`, …) live in `microswim::cli`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use microswim::app::{Application, shutdown_signal};
use microswim::cli;
use microswim::config::{LogFormat, ServiceConfig};

#[derive(Debug, Parser)]
#[command(
    name = "microswim",
    version,
    about = "Micro-swimmer state estimation and control"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the HTTP/WebSocket estimation service.
    Serve(Box<ServeArgs>),
    /// Probe a running service: exit 0 iff `GET URL` answers 200.
    Healthcheck(HealthcheckArgs),
    /// Simulate a scenario: CSV of truth, measurements and estimates.
    Simulate(cli::simulate::SimulateArgs),
    /// Run SDC and EKF over a recorded run and compare them with the raw measurement.
    Estimate(cli::estimate::EstimateArgs),
    /// Figure-8 tracking with estimator-only feedback (thesis §5.2).
    ClosedLoop(cli::closed_loop::ClosedLoopArgs),
    /// Fit the SDC weights ρ to a recorded run against a camera benchmark.
    Optimize(cli::optimize::OptimizeArgs),
    /// API keys: create (prints the token once), list, revoke.
    Keys(cli::keys::KeysArgs),
    /// A virtual swimmer: a simulated run streamed to a running service (watch it at /).
    Demo(cli::demo::DemoArgs),
}

/// Flags override the environment (`MICROSWIM_<KEY>`), which overrides the config file.
#[derive(Debug, Args)]
struct ServeArgs {
    /// TOML config file (keys as in the documentation of `microswim::config`).
    #[arg(long, env = "MICROSWIM_CONFIG")]
    config: Option<PathBuf>,
    /// Listen address [default: 127.0.0.1:8080].
    #[arg(long, env = "MICROSWIM_LISTEN")]
    listen: Option<SocketAddr>,
    /// Largest number of sessions [default: 4096].
    #[arg(long)]
    max_sessions: Option<usize>,
    /// Idle time after which a session expires, s [default: 900].
    #[arg(long)]
    session_ttl_secs: Option<f64>,
    /// Largest WebSocket message, bytes [default: 8192].
    #[arg(long)]
    max_ws_message_bytes: Option<usize>,
    /// Replies buffered per WebSocket [default: 64].
    #[arg(long)]
    ws_queue_depth: Option<usize>,
    /// WebSocket ping interval, s [default: 15].
    #[arg(long)]
    ws_ping_interval_secs: Option<f64>,
    /// REST request timeout, s [default: 30].
    #[arg(long)]
    request_timeout_secs: Option<f64>,
    /// Graceful shutdown budget, s [default: 10].
    #[arg(long)]
    shutdown_grace_secs: Option<f64>,
    /// Log format [default: pretty on a terminal, else json].
    #[arg(long, value_parser = ["json", "pretty"])]
    log_format: Option<String>,
    /// Largest batch, frames [default: 1024].
    #[arg(long)]
    max_batch_frames: Option<usize>,
    /// Simulated feeds running at once (`POST /v1/sessions/{id}/simulation`) [default: 16].
    #[arg(long)]
    max_simulations: Option<usize>,
    /// Durable store (SQLite file) [default: microswim.db]; "" runs without a store.
    #[arg(long)]
    db_path: Option<String>,
    /// PostgreSQL store (postgres://user:password@host:port/db) instead of the SQLite file.
    #[arg(long)]
    db_url: Option<String>,
    /// This replica's name in the PostgreSQL store's session leases [default: hostname:port].
    #[arg(long)]
    replica_id: Option<String>,
    /// PostgreSQL store: seconds a session lease lasts unrenewed [default: 2].
    #[arg(long)]
    lease_secs: Option<f64>,
    /// Store durability: normal (survives kill -9) or full (also power loss) [default: normal].
    #[arg(long, value_parser = ["normal", "full"])]
    db_synchronous: Option<String>,
    /// Authentication: required, off, or auto (required, but open on loopback with no keys)
    /// [default: auto].
    #[arg(long, value_parser = ["auto", "required", "off"])]
    auth: Option<String>,
    /// A file holding the bootstrap admin token (else MICROSWIM_BOOTSTRAP_KEY).
    #[arg(long)]
    bootstrap_key_file: Option<PathBuf>,
    /// A second address serving only GET /metrics, open (for Prometheus).
    #[arg(long)]
    metrics_listen: Option<SocketAddr>,
    /// Live sessions per tenant [default: 1024].
    #[arg(long)]
    tenant_max_sessions: Option<usize>,
    /// Queued and running jobs per tenant [default: 4].
    #[arg(long)]
    tenant_max_jobs: Option<usize>,
    /// REST requests per tenant and second [default: 2000].
    #[arg(long)]
    tenant_requests_per_sec: Option<f64>,
    /// Failed authentications per client address and minute [default: 30].
    #[arg(long)]
    auth_failures_per_min: Option<f64>,
    /// Delete closed recordings older than this, s [default: keep].
    #[arg(long)]
    retention_max_age_secs: Option<f64>,
    /// Delete the oldest closed recordings while all hold more than this, bytes [default: no
    /// limit].
    #[arg(long)]
    retention_max_bytes: Option<u64>,
    /// How often the retention policy runs, s [default: 60].
    #[arg(long)]
    retention_interval_secs: Option<f64>,
    /// A WebSocket frame later than this behind its stream's clock is answered `overloaded`
    /// without a step, ms; 0 turns shedding off [default: 100].
    #[arg(long)]
    overload_deadline_ms: Option<f64>,
    /// Also run a virtual swimmer against this service (`microswim demo`, forever): open
    /// http://127.0.0.1:8080/ to watch it.
    #[arg(long)]
    demo: bool,
}

impl ServeArgs {
    /// The flags that were given, as config keys.
    fn flags(&self) -> toml::Table {
        let mut t = toml::Table::new();
        let mut put = |k: &str, v: Option<toml::Value>| {
            if let Some(v) = v {
                t.insert(k.to_string(), v);
            }
        };
        let int = |v: Option<usize>| v.map(|v| toml::Value::Integer(v as i64));
        let float = |v: Option<f64>| v.map(toml::Value::Float);
        let string = |v: Option<String>| v.map(toml::Value::String);
        put("listen", string(self.listen.map(|a| a.to_string())));
        put("max_sessions", int(self.max_sessions));
        put("session_ttl_secs", float(self.session_ttl_secs));
        put("max_ws_message_bytes", int(self.max_ws_message_bytes));
        put("ws_queue_depth", int(self.ws_queue_depth));
        put("ws_ping_interval_secs", float(self.ws_ping_interval_secs));
        put("request_timeout_secs", float(self.request_timeout_secs));
        put("shutdown_grace_secs", float(self.shutdown_grace_secs));
        put("log_format", string(self.log_format.clone()));
        put("max_batch_frames", int(self.max_batch_frames));
        put("max_simulations", int(self.max_simulations));
        put("db_path", string(self.db_path.clone()));
        put("db_url", string(self.db_url.clone()));
        put("replica_id", string(self.replica_id.clone()));
        put("lease_secs", float(self.lease_secs));
        put("db_synchronous", string(self.db_synchronous.clone()));
        put("auth", string(self.auth.clone()));
        put(
            "bootstrap_key_file",
            string(
                self.bootstrap_key_file
                    .as_ref()
                    .map(|p| p.display().to_string()),
            ),
        );
        put(
            "metrics_listen",
            string(self.metrics_listen.map(|a| a.to_string())),
        );
        put("tenant_max_sessions", int(self.tenant_max_sessions));
        put("tenant_max_jobs", int(self.tenant_max_jobs));
        put(
            "tenant_requests_per_sec",
            float(self.tenant_requests_per_sec),
        );
        put("auth_failures_per_min", float(self.auth_failures_per_min));
        put("retention_max_age_secs", float(self.retention_max_age_secs));
        put(
            "retention_max_bytes",
            self.retention_max_bytes
                .map(|v| toml::Value::Integer(v.min(i64::MAX as u64) as i64)),
        );
        put(
            "retention_interval_secs",
            float(self.retention_interval_secs),
        );
        put("overload_deadline_ms", float(self.overload_deadline_ms));
        t
    }
}

#[derive(Debug, Args)]
struct HealthcheckArgs {
    /// URL to probe (plain http).
    #[arg(long, default_value = "http://127.0.0.1:8080/healthz")]
    url: String,
    /// Connect and read timeout, s.
    #[arg(long, default_value_t = 3.0)]
    timeout_secs: f64,
}

fn main() -> ExitCode {
    let args = Cli::parse();
    let offline = match &args.command {
        Command::Serve(a) => return serve(a),
        Command::Healthcheck(a) => return healthcheck(a),
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Estimate(a) => cli::estimate::run(a),
        Command::ClosedLoop(a) => cli::closed_loop::run(a),
        Command::Optimize(a) => cli::optimize::run(a),
        Command::Keys(a) => cli::keys::run(a),
        Command::Demo(a) => cli::demo::run(a),
    };
    match offline {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn serve(args: &ServeArgs) -> ExitCode {
    let env = |k: &str| std::env::var(k).ok();
    let config = match ServiceConfig::load(args.config.as_deref(), &env, &args.flags()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("microswim serve: {e}");
            return ExitCode::from(2);
        }
    };
    init_logging(&config);
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            tracing::error!(error = %e, "cannot start the runtime");
            return ExitCode::FAILURE;
        }
    };
    let demo = args.demo;
    let result = runtime.block_on(async move {
        let app = Application::build(config).await?;
        if demo {
            let addr = app.local_addr()?;
            let args = cli::demo::DemoArgs {
                url: format!("http://{addr}"),
                key: app
                    .state()
                    .config
                    .bootstrap_key
                    .as_ref()
                    .map(|t| t.reveal()),
                estimator: "sdc".into(),
                seed: 1,
                speed: 1.0,
                runs: 0,
                thrust_gain: 1.0,
                torque_gain: 1.0,
                dropout: 0.0,
                closed_loop: false,
            };
            tokio::spawn(async move {
                // Give the listener a moment to serve.
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
                if let Err(e) = cli::demo::stream(args).await {
                    tracing::warn!(error = %e, "the demo swimmer stopped");
                }
            });
        }
        app.run_until_stopped(shutdown_signal()).await
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!(error = %e, "service failed");
            ExitCode::FAILURE
        }
    }
}

fn init_logging(config: &ServiceConfig) {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match config.resolved_log_format(std::io::stderr().is_terminal()) {
        LogFormat::Json => builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .with_span_list(false)
            .init(),
        LogFormat::Pretty => builder.pretty().init(),
    }
}

fn healthcheck(args: &HealthcheckArgs) -> ExitCode {
    match probe(
        &args.url,
        Duration::from_secs_f64(args.timeout_secs.max(0.1)),
    ) {
        Ok(200) => ExitCode::SUCCESS,
        Ok(status) => {
            eprintln!("healthcheck: {} answered {status}", args.url);
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("healthcheck: {}: {e}", args.url);
            ExitCode::FAILURE
        }
    }
}

/// `GET url` over HTTP/1.1 on a plain TCP stream; returns the status code.
fn probe(url: &str, timeout: Duration) -> std::io::Result<u16> {
    let invalid = |m: &str| std::io::Error::new(std::io::ErrorKind::InvalidInput, m.to_string());
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| invalid("only http:// URLs are supported"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if authority.is_empty() {
        return Err(invalid("missing host"));
    }
    let with_port = if authority
        .rsplit_once(':')
        .is_some_and(|(_, p)| p.parse::<u16>().is_ok())
    {
        authority.to_string()
    } else {
        format!("{authority}:80")
    };
    let addr = with_port
        .to_socket_addrs()?
        .next()
        .ok_or_else(|| invalid("host did not resolve"))?;
    let mut stream = TcpStream::connect_timeout(&addr, timeout)?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {authority}\r\nUser-Agent: microswim-healthcheck\r\nConnection: close\r\n\r\n"
    )?;
    let mut head = [0u8; 64];
    let mut n = 0;
    while n < 12 {
        let k = stream.read(&mut head[n..])?;
        if k == 0 {
            break;
        }
        n += k;
    }
    let line = String::from_utf8_lossy(&head[..n]);
    let mut parts = line.split_whitespace();
    match (
        parts.next(),
        parts.next().and_then(|s| s.parse::<u16>().ok()),
    ) {
        (Some(v), Some(code)) if v.starts_with("HTTP/1.") => Ok(code),
        _ => Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            "not an HTTP response",
        )),
    }
}

//! The PostgreSQL backend (`db_url = "postgres://…"`): the same records and the same
//! acknowledgement contract as the SQLite store, in a server several replicas share.
//!
//! ## Schema and migrations
//! [`MIGRATIONS`] are applied in order at connect, each once, in one transaction under a
//! transaction-level advisory lock (replicas starting together migrate once); applied versions
//! are rows of `microswim_schema`. A database with a version this build does not know is
//! refused ([`StoreError::UnknownSchema`]) and left untouched.
//! * `sessions`: id, configuration JSON, creation and closing times, the running totals
//!   the listing reports (`next_seq`, `last_t`, `events`), so that listing reads one table,
//!   and the session's lease (`owner`, `lease_until`, `wanted_by`; `session/lease.rs`).
//! * `frame_chunks`: one row per acknowledged append call: its frames as the frame-log records
//!   of `log.rs` back to back (checksummed; the record's session field is 0 here, the row's
//!   `sid` says whose they are), `first_seq..=last_seq`.
//! * `events`, `api_keys`: as in SQLite.
//! * `jobs`: the shared job queue (`jobs/shared.rs`).
//!
//! Nothing has been released, so the schema is one migration; the next change adds version 2.
//!
//! ## Writes
//! One writer thread owns one connection and commits everything queued together, one
//! transaction per group, with PostgreSQL's `synchronous_commit` (the server's default, `on`):
//! an [`Ack`] resolves `Ok` only after the server has made the group durable. Each write is a
//! guarded statement that either changes nothing and is refused (unknown or closed session,
//! wrong `seq`: `UPDATE … WHERE next_seq = $expected … RETURNING`) or succeeds, so a refusal
//! does not spoil its group; a database error aborts the group, which is then retried one write
//! per transaction so that only the failing write fails. A broken connection is reopened at the
//! next group. Reads run on a second connection (`REPEATABLE READ` for a whole record): every
//! acknowledged write is committed, so every read sees it.

use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use postgres::{Client, IsolationLevel, NoTls, Statement, Transaction};

use super::log as frame_log;
use super::types::{Counters, Ownership, RowId};
use super::writer::{self, Ack, Done, Write, check_seq};
use super::{
    EventRecord, FrameRecord, RecordingSize, SessionRecord, SessionRow, StoreError, StoreOptions,
    StoreStats,
};
use crate::auth::{KeyId, KeyRecord, Role, SecretHash, TenantId};
use crate::ids::Seq;

/// Session field of the frame records kept in `frame_chunks` (the row's `sid` is the owner).
const RECORD_SID: RowId = RowId(0);

/// The key of the advisory lock migrations run under.
const MIGRATION_LOCK: i64 = 0x6d69_6372_6f73_7769; // "microswi"

/// Versioned migrations, applied in order; never edit one that has shipped, add the next.
pub const MIGRATIONS: &[(i32, &str)] = &[(
    1,
    "
CREATE TABLE sessions (
    sid           bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    id            text   NOT NULL UNIQUE,
    config_json   text   NOT NULL,
    created_at_ms bigint NOT NULL,
    closed_at_ms  bigint,
    next_seq      bigint NOT NULL DEFAULT 0 CHECK (next_seq >= 0),
    last_t        double precision,
    events        bigint NOT NULL DEFAULT 0,
    -- The session's lease (session/lease.rs): the replica serving it, until when by the
    -- server's clock (NULL: released), and the replica that asked for it.
    owner         text,
    lease_until   timestamptz,
    wanted_by     text
);
CREATE TABLE frame_chunks (
    sid       bigint NOT NULL REFERENCES sessions (sid) ON DELETE CASCADE,
    first_seq bigint NOT NULL,
    last_seq  bigint NOT NULL,
    records   bytea  NOT NULL,
    PRIMARY KEY (sid, first_seq)
);
CREATE TABLE events (
    eid          bigint GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    sid          bigint NOT NULL REFERENCES sessions (sid) ON DELETE CASCADE,
    at_seq       bigint NOT NULL,
    kind         text   NOT NULL,
    payload_json text   NOT NULL,
    at_ms        bigint NOT NULL
);
CREATE INDEX events_by_session ON events (sid, eid);
CREATE TABLE api_keys (
    id            text   PRIMARY KEY,
    tenant        text   NOT NULL,
    role          text   NOT NULL CHECK (role IN ('admin', 'operator', 'viewer')),
    secret_sha256 bytea  NOT NULL CHECK (octet_length(secret_sha256) = 32),
    label         text   NOT NULL DEFAULT '',
    created_at_ms bigint NOT NULL,
    revoked_at_ms bigint
);
-- The shared job queue (jobs/shared.rs).
CREATE TABLE jobs (
    id               text    PRIMARY KEY,
    tenant           text    NOT NULL,
    kind             text    NOT NULL,
    name             text    NOT NULL,
    request_json     text    NOT NULL,
    status           jsonb   NOT NULL,
    state            text    NOT NULL
                     CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    cancel_requested boolean NOT NULL DEFAULT false,
    owner            text,
    heartbeat        timestamptz,
    attempts         integer NOT NULL DEFAULT 0,
    created_at_ms    bigint  NOT NULL,
    finished_at_ms   bigint
);
CREATE INDEX jobs_waiting ON jobs (created_at_ms) WHERE state IN ('queued', 'running');
",
)];

/// The newest schema version this build writes.
pub fn schema_version() -> i32 {
    MIGRATIONS.last().map_or(0, |m| m.0)
}

/// A job of the shared queue (PostgreSQL): what it is, its request as submitted (validated)
/// and its status as the API shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    /// Job id.
    pub id: String,
    /// The tenant that submitted it.
    pub tenant: String,
    /// `rho-optimization` or `replay`.
    pub kind: String,
    /// Its label.
    pub name: String,
    /// The request, JSON (the jobs layer's own format).
    pub request_json: String,
    /// The status as the API renders it (JSON).
    pub status: serde_json::Value,
    /// `queued`, `running`, `succeeded`, `failed` or `cancelled`.
    pub state: String,
    /// A cancellation was requested.
    pub cancel_requested: bool,
    /// The replica running it (or that ran it).
    pub owner: Option<String>,
    /// Times it was started.
    pub attempts: i32,
    /// Submission time, Unix ms.
    pub created_at_ms: i64,
}

/// The answer to [`PgStore::acquire_lease`].
#[derive(Debug, Clone, PartialEq)]
pub enum LeaseGrant {
    /// This replica holds the lease now. `previous` held it before (`None`: nobody since the
    /// session was written without an owner); `previous` being this replica means nobody
    /// else took it since, so a copy of the session in memory is current.
    Acquired {
        /// The previous holder.
        previous: Option<String>,
    },
    /// Replica `owner` holds it for `remaining` more (it has been asked to hand it over).
    Held {
        /// The holder.
        owner: String,
        /// Until its lease expires, by the server's clock.
        remaining: Duration,
    },
    /// No open session with this id.
    Missing,
}

/// What the writer thread receives.
enum Op {
    Write(Write, Done),
}

/// The PostgreSQL store: see the module docs. Share it as `Arc`; dropping it commits what is
/// queued and stops the writer.
pub struct PgStore {
    tx: Option<SyncSender<Op>>,
    thread: Option<JoinHandle<()>>,
    reader: Reader,
    counters: Arc<Counters>,
    owner: Ownership,
}

/// A connection that reopens itself after it broke.
struct Conn {
    config: postgres::Config,
    client: Option<Client>,
}

impl Conn {
    fn open(config: &postgres::Config) -> Result<Conn, StoreError> {
        let client = config.connect(NoTls)?;
        Ok(Conn {
            config: config.clone(),
            client: Some(client),
        })
    }

    /// Runs `f` on the connection; a database failure drops it (the next use opens a new
    /// one: a connection the server ended is not always seen as closed at once).
    fn run<T>(
        &mut self,
        f: impl FnOnce(&mut Client) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let out = self.get().and_then(f);
        if matches!(out, Err(StoreError::Postgres(_))) {
            self.client = None;
        }
        out
    }

    fn get(&mut self) -> Result<&mut Client, StoreError> {
        if self.client.as_ref().is_none_or(Client::is_closed) {
            self.client = None;
            self.client = Some(self.config.connect(NoTls)?);
        }
        Ok(self.client.as_mut().expect("just connected"))
    }
}

impl PgStore {
    /// Connects to `url` (`postgres://user@host:port/db`, libpq syntax also accepted), applies
    /// the missing migrations and starts the writer.
    pub fn connect(url: &str, opts: StoreOptions) -> Result<PgStore, StoreError> {
        Self::connect_as(url, opts, Ownership::anonymous())
    }

    /// [`PgStore::connect`] for replica `owner.replica`: the sessions it creates are leased
    /// to it, and it writes only to sessions whose lease it holds (or that have no owner).
    pub fn connect_as(
        url: &str,
        opts: StoreOptions,
        owner: Ownership,
    ) -> Result<PgStore, StoreError> {
        let mut config: postgres::Config = url
            .parse()
            .map_err(|e| StoreError::Invalid(format!("db_url: {e}")))?;
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(5));
        }
        config.application_name("microswim");
        // The client blocks on a runtime of its own, which panics on a thread that drives an
        // async runtime: every connection lives on a thread of the store's.
        let (tx, rx) = mpsc::sync_channel(opts.queue_capacity.max(1));
        let counters = Arc::new(Counters::default());
        let c = counters.clone();
        let max_frames = opts.max_group_frames.max(1);
        let (ready_tx, ready_rx) = mpsc::sync_channel(1);
        let writer_config = config.clone();
        let writer_owner = owner.clone();
        let thread = std::thread::Builder::new()
            .name("microswim-pg-store".into())
            .spawn(move || {
                let opened =
                    Conn::open(&writer_config).and_then(|mut w| migrate(w.get()?).map(|()| w));
                match opened {
                    Ok(w) => {
                        let _ = ready_tx.send(Ok(()));
                        run(w, rx, max_frames, &c, &writer_owner);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| StoreError::Invalid(format!("cannot start the writer thread: {e}")))?;
        ready_rx.recv().map_err(|_| StoreError::Closed)??;
        let reader = Reader::start(&config)?;
        Ok(PgStore {
            tx: Some(tx),
            thread: Some(thread),
            reader,
            counters,
            owner,
        })
    }

    /// Every session, by id.
    pub fn list_sessions(&self) -> Result<Vec<SessionRow>, StoreError> {
        self.read(|c| sessions(c, None))
    }

    /// One session, if it exists.
    pub fn session(&self, id: &str) -> Result<Option<SessionRow>, StoreError> {
        let id = id.to_string();
        self.read(move |c| Ok(sessions(c, Some(&id))?.pop()))
    }

    /// A session's frames in `seq` order.
    pub fn frames(&self, id: &str) -> Result<Vec<FrameRecord>, StoreError> {
        self.of_session(id, |tx, id, sid| frames(tx, id, sid))
    }

    /// A session's events in order.
    pub fn events(&self, id: &str) -> Result<Vec<EventRecord>, StoreError> {
        self.of_session(id, |tx, _, sid| events(tx, sid))
    }

    /// Reads `f` of session `id` (its id and row id given) in one snapshot.
    fn of_session<T: Send + 'static>(
        &self,
        id: &str,
        f: fn(&mut Transaction<'_>, &str, i64) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let id = id.to_string();
        self.read(move |c| {
            let mut tx = snapshot(c)?;
            let sid = sid_of(&mut tx, &id)?;
            let out = f(&mut tx, &id, sid)?;
            tx.commit()?;
            Ok(out)
        })
    }

    /// A session's whole record, read in one snapshot.
    pub fn record(&self, id: &str) -> Result<SessionRecord, StoreError> {
        let id = id.to_string();
        self.read(move |c| {
            let id = id.as_str();
            let mut tx = snapshot(c)?;
            let row = sessions(&mut tx, Some(id))?
                .pop()
                .ok_or_else(|| StoreError::UnknownSession(id.to_string()))?;
            let sid = sid_of(&mut tx, id)?;
            let frames = frames(&mut tx, id, sid)?;
            let events = events(&mut tx, sid)?;
            tx.commit()?;
            Ok(SessionRecord {
                row,
                frames,
                events,
            })
        })
    }

    /// Every recording's size: configuration, frame records and event payloads, in bytes.
    pub fn recording_sizes(&self) -> Result<Vec<RecordingSize>, StoreError> {
        let rows = self.read(|c| {
            Ok(c.query(
                "SELECT s.id, s.closed_at_ms, octet_length(s.config_json)::bigint
                     + COALESCE((SELECT sum(octet_length(c.records)) FROM frame_chunks c WHERE c.sid = s.sid), 0)::bigint
                     + COALESCE((SELECT sum(octet_length(e.payload_json)) FROM events e WHERE e.sid = s.sid), 0)::bigint
                 FROM sessions s ORDER BY s.sid",
                &[],
            )?)
        })?;
        Ok(rows
            .iter()
            .map(|r| RecordingSize {
                id: r.get(0),
                closed_at_ms: r.get(1),
                bytes: r.get::<_, i64>(2).max(0) as u64,
            })
            .collect())
    }

    /// The replica this store writes for.
    pub fn ownership(&self) -> &Ownership {
        &self.owner
    }

    /// Takes the lease of open session `id` for this replica if nobody holds it (no owner,
    /// expired or released) or this replica does; otherwise records that this replica wants
    /// it (the holder hands it over at its next renewal unless it still serves the session)
    /// and says for how long it is held. Times are the server's (`clock_timestamp()`), so
    /// replicas' clocks need not agree.
    pub fn acquire_lease(&self, id: &str) -> Result<LeaseGrant, StoreError> {
        let (id, me, secs) = (
            id.to_string(),
            self.owner.replica.to_string(),
            self.owner.lease_secs(),
        );
        self.read(move |c| {
            let taken = c.query_opt(
                "UPDATE sessions s
                 SET owner = $2, lease_until = clock_timestamp() + make_interval(secs => $3),
                     wanted_by = NULL
                 FROM (SELECT sid, owner FROM sessions
                       WHERE id = $1 AND closed_at_ms IS NULL FOR UPDATE) AS cur
                 WHERE s.sid = cur.sid
                   AND (cur.owner IS NULL OR cur.owner = $2 OR s.lease_until IS NULL
                        OR s.lease_until < clock_timestamp())
                 RETURNING cur.owner",
                &[&id, &me, &secs],
            )?;
            if let Some(row) = taken {
                return Ok(LeaseGrant::Acquired {
                    previous: row.get(0),
                });
            }
            let held = c.query_opt(
                "UPDATE sessions SET wanted_by = $2 WHERE id = $1 AND closed_at_ms IS NULL
                 RETURNING owner,
                     GREATEST(0, EXTRACT(EPOCH FROM lease_until - clock_timestamp()))::float8",
                &[&id, &me],
            )?;
            Ok(match held {
                None => LeaseGrant::Missing,
                Some(row) => LeaseGrant::Held {
                    owner: row.get::<_, Option<String>>(0).unwrap_or_default(),
                    remaining: Duration::from_secs_f64(
                        row.get::<_, Option<f64>>(1)
                            .unwrap_or(0.0)
                            .clamp(0.0, 3600.0),
                    ),
                },
            })
        })
    }

    /// Extends this replica's leases of the open sessions `ids`; answers the ids still
    /// leased to it, each with whether another replica asked for it. An id missing from the
    /// answer is another replica's now (or closed, or deleted).
    pub fn renew_leases(&self, ids: Vec<String>) -> Result<Vec<(String, bool)>, StoreError> {
        let (me, secs) = (self.owner.replica.to_string(), self.owner.lease_secs());
        self.read(move |c| {
            Ok(c.query(
                "UPDATE sessions SET lease_until = clock_timestamp() + make_interval(secs => $3)
                 WHERE owner = $1 AND id = ANY($2) AND closed_at_ms IS NULL
                 RETURNING id, COALESCE(wanted_by <> $1, false)",
                &[&me, &ids, &secs],
            )?
            .iter()
            .map(|r| (r.get(0), r.get(1)))
            .collect())
        })
    }

    /// Of the sessions `ids`, those another replica owns now, or that are closed or gone
    /// (copies of them here are stale).
    pub fn not_owned(&self, ids: Vec<String>) -> Result<Vec<String>, StoreError> {
        let me = self.owner.replica.to_string();
        self.read(move |c| {
            Ok(c.query(
                "SELECT i.id FROM unnest($2::text[]) AS i (id)
                 LEFT JOIN sessions s ON s.id = i.id
                 WHERE s.id IS NULL OR s.closed_at_ms IS NOT NULL OR s.owner IS DISTINCT FROM $1",
                &[&me, &ids],
            )?
            .iter()
            .map(|r| r.get(0))
            .collect())
        })
    }

    /// Gives up this replica's leases of `ids` at once (handover, shutdown): the next replica
    /// asked takes them without waiting for them to expire. Returns how many it held.
    pub fn release_leases(&self, ids: Vec<String>) -> Result<u64, StoreError> {
        let me = self.owner.replica.to_string();
        self.read(move |c| {
            Ok(c.execute(
                "UPDATE sessions SET lease_until = NULL WHERE owner = $1 AND id = ANY($2)",
                &[&me, &ids],
            )?)
        })
    }

    /// Adds a job to the shared queue: `owner` `Some(me)` when this replica runs it at once
    /// (state `running`), `None` to leave it `queued` for any replica.
    pub fn insert_job(&self, job: JobRow) -> Result<(), StoreError> {
        self.once(move |c| {
            c.execute(
                "INSERT INTO jobs (id, tenant, kind, name, request_json, status, state, owner,
                     heartbeat, attempts, created_at_ms)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8,
                     CASE WHEN $8::text IS NULL THEN NULL ELSE clock_timestamp() END, $9, $10)",
                &[
                    &job.id,
                    &job.tenant,
                    &job.kind,
                    &job.name,
                    &job.request_json,
                    &postgres::types::Json(&job.status),
                    &job.state,
                    &job.owner,
                    &job.attempts,
                    &job.created_at_ms,
                ],
            )?;
            Ok(())
        })
    }

    /// Queued and running jobs: (all, `tenant`'s).
    pub fn active_jobs(&self, tenant: &str) -> Result<(i64, i64), StoreError> {
        let tenant = tenant.to_string();
        self.read(move |c| {
            let r = c.query_one(
                "SELECT count(*), count(*) FILTER (WHERE tenant = $1) FROM jobs
                 WHERE state IN ('queued', 'running')",
                &[&tenant],
            )?;
            Ok((r.get(0), r.get(1)))
        })
    }

    /// Takes the oldest job waiting for a replica for this one: queued, or running on a
    /// replica whose heartbeat is older than `stale` (it died). `FOR UPDATE SKIP LOCKED`: two
    /// replicas claiming at once take different jobs.
    pub fn claim_job(&self, stale: Duration) -> Result<Option<JobRow>, StoreError> {
        let (me, secs) = (self.owner.replica.to_string(), stale.as_secs_f64());
        self.once(move |c| {
            let row = c.query_opt(
                "UPDATE jobs SET owner = $1, heartbeat = clock_timestamp(), state = 'running',
                     attempts = attempts + 1
                 WHERE id = (
                     SELECT id FROM jobs
                     WHERE (state = 'queued' AND NOT cancel_requested)
                        OR (state = 'running'
                            AND heartbeat < clock_timestamp() - make_interval(secs => $2))
                     ORDER BY created_at_ms LIMIT 1 FOR UPDATE SKIP LOCKED)
                 RETURNING id, tenant, kind, name, request_json, status, state,
                     cancel_requested, owner, attempts, created_at_ms",
                &[&me, &secs],
            )?;
            Ok(row.map(|r| job_row(&r)))
        })
    }

    /// Writes the status of a job this replica runs and renews its heartbeat; `Ok(None)` when
    /// it is not this replica's any more (another took it over), else whether a cancellation
    /// was requested. `finished_at_ms` marks it finished.
    pub fn update_job(
        &self,
        id: &str,
        state: &str,
        status: serde_json::Value,
        finished_at_ms: Option<i64>,
    ) -> Result<Option<bool>, StoreError> {
        let (id, state, me) = (
            id.to_string(),
            state.to_string(),
            self.owner.replica.to_string(),
        );
        self.read(move |c| {
            let row = c.query_opt(
                "UPDATE jobs SET status = $3, state = $4, heartbeat = clock_timestamp(),
                     finished_at_ms = $5
                 WHERE id = $1 AND owner = $2 AND state = 'running'
                 RETURNING cancel_requested",
                &[
                    &id,
                    &me,
                    &postgres::types::Json(&status),
                    &state,
                    &finished_at_ms,
                ],
            )?;
            Ok(row.map(|r| r.get(0)))
        })
    }

    /// Gives a running job of this replica back to the queue (shutdown) with `status`.
    pub fn requeue_job(&self, id: &str, status: serde_json::Value) -> Result<bool, StoreError> {
        let (id, me) = (id.to_string(), self.owner.replica.to_string());
        self.read(move |c| {
            Ok(c.execute(
                "UPDATE jobs SET state = 'queued', owner = NULL, heartbeat = NULL, status = $3
                 WHERE id = $1 AND owner = $2 AND state = 'running'",
                &[&id, &me, &postgres::types::Json(&status)],
            )? == 1)
        })
    }

    /// Requests a job's cancellation. A queued one is cancelled at once with `cancelled`
    /// as its status; a running one is told at its replica's next heartbeat. Returns the
    /// row as it is now (`None`: no such job).
    pub fn cancel_job(
        &self,
        id: &str,
        cancelled: serde_json::Value,
        at_ms: i64,
    ) -> Result<Option<JobRow>, StoreError> {
        let id = id.to_string();
        self.read(move |c| {
            c.execute(
                "UPDATE jobs SET state = 'cancelled', cancel_requested = true, status = $2,
                     finished_at_ms = $3
                 WHERE id = $1 AND state = 'queued'",
                &[&id, &postgres::types::Json(&cancelled), &at_ms],
            )?;
            c.execute(
                "UPDATE jobs SET cancel_requested = true,
                     status = jsonb_set(status, '{cancel_requested}', 'true')
                 WHERE id = $1 AND state = 'running'",
                &[&id],
            )?;
            Ok(
                c.query_opt(&format!("{JOB_COLUMNS} WHERE id = $1"), &[&id])?
                    .map(|r| job_row(&r)),
            )
        })
    }

    /// Deletes a job's row, whatever its state (`false`: there was none).
    pub fn delete_job(&self, id: &str) -> Result<bool, StoreError> {
        let id = id.to_string();
        self.read(move |c| Ok(c.execute("DELETE FROM jobs WHERE id = $1", &[&id])? == 1))
    }

    /// One job.
    pub fn job(&self, id: &str) -> Result<Option<JobRow>, StoreError> {
        let id = id.to_string();
        self.read(move |c| {
            Ok(
                c.query_opt(&format!("{JOB_COLUMNS} WHERE id = $1"), &[&id])?
                    .map(|r| job_row(&r)),
            )
        })
    }

    /// Every job, newest first (finished ones until [`PgStore::prune_jobs`] drops them).
    pub fn jobs(&self) -> Result<Vec<JobRow>, StoreError> {
        self.read(|c| {
            Ok(c.query(
                &format!("{JOB_COLUMNS} ORDER BY created_at_ms DESC, id"),
                &[],
            )?
            .iter()
            .map(job_row)
            .collect())
        })
    }

    /// Deletes finished jobs that finished before `before_ms`, and the oldest finished ones
    /// beyond `keep`; returns how many.
    pub fn prune_jobs(&self, before_ms: i64, keep: i64) -> Result<u64, StoreError> {
        self.read(move |c| {
            Ok(c.execute(
                "DELETE FROM jobs WHERE finished_at_ms IS NOT NULL AND (finished_at_ms < $1
                     OR id NOT IN (SELECT id FROM jobs WHERE finished_at_ms IS NOT NULL
                                   ORDER BY finished_at_ms DESC LIMIT $2))",
                &[&before_ms, &keep],
            )?)
        })
    }

    /// Writer counters since connect (the SQLite-only fields stay 0).
    pub fn stats(&self) -> StoreStats {
        self.counters.writer_stats()
    }

    /// Every key record, revoked ones included, by id.
    pub fn keys(&self) -> Result<Vec<KeyRecord>, StoreError> {
        self.read(list_keys)
    }

    /// Adds a key. Fails with [`StoreError::Invalid`] if its id exists.
    pub fn insert_key(&self, r: &KeyRecord) -> Result<(), StoreError> {
        let exists = format!("key {} exists", r.id);
        let r = r.clone();
        let n = self.once(move |c| {
            Ok(c.execute(
                "INSERT INTO api_keys (id, tenant, role, secret_sha256, label, created_at_ms, revoked_at_ms)
                 VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (id) DO NOTHING",
                &[
                    &r.id.as_str(),
                    &r.tenant.as_str(),
                    &r.role.as_str(),
                    &&r.hash.0[..],
                    &r.label,
                    &r.created_at_ms,
                    &r.revoked_at_ms,
                ],
            )?)
        })?;
        if n == 0 {
            return Err(StoreError::Invalid(exists));
        }
        Ok(())
    }

    /// Revokes a key (see [`super::Store::revoke_key`]).
    pub fn revoke_key(&self, id: &KeyId, at_ms: i64) -> Result<Option<KeyRecord>, StoreError> {
        let id = id.clone();
        self.once(move |c| {
            c.execute(
                "UPDATE api_keys SET revoked_at_ms = $2 WHERE id = $1 AND revoked_at_ms IS NULL",
                &[&id.as_str(), &at_ms],
            )?;
            Ok(list_keys(c)?.into_iter().find(|r| r.id == id))
        })
    }

    /// Commits everything queued and stops the writer.
    pub fn close(mut self) -> Result<(), StoreError> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> Result<(), StoreError> {
        writer::stop(&mut self.tx, &mut self.thread)
    }

    /// Queues a write [`super::Store`] validated to the writer.
    pub(super) fn write(&self, w: Write) -> Ack {
        let (done, ack) = Ack::pair();
        match &self.tx {
            Some(tx) if tx.send(Op::Write(w, done)).is_ok() => ack,
            _ => Ack::ready(Err(StoreError::Closed)),
        }
    }

    /// Runs the read `f` on the read thread's connection. A database failure drops the
    /// connection, and the read is tried once more on a new one: a connection the server ended
    /// since the last read (a restart, a failover) costs no error. Reads change nothing, so a
    /// retry is safe.
    fn read<T: Send + 'static>(
        &self,
        f: impl Fn(&mut Client) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        self.reader.call(move |conn| match conn.run(&f) {
            Err(StoreError::Postgres(_)) => conn.run(&f),
            other => other,
        })
    }

    /// Runs `f` once on the read thread's connection (for writes outside the frame path).
    fn once<T: Send + 'static>(
        &self,
        f: impl FnOnce(&mut Client) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        self.reader.call(move |conn| conn.run(f))
    }
}

/// A job of the read thread.
type ReadJob = Box<dyn FnOnce(&mut Conn) + Send>;

/// The thread that owns the read connection and runs reads one at a time.
struct Reader {
    tx: Mutex<Option<mpsc::Sender<ReadJob>>>,
    thread: Option<JoinHandle<()>>,
}

impl Reader {
    fn start(config: &postgres::Config) -> Result<Reader, StoreError> {
        let (tx, rx) = mpsc::channel::<ReadJob>();
        let (ready_tx, ready_rx) = mpsc::sync_channel(1);
        let config = config.clone();
        let thread = std::thread::Builder::new()
            .name("microswim-pg-read".into())
            .spawn(move || match Conn::open(&config) {
                Ok(mut conn) => {
                    let _ = ready_tx.send(Ok(()));
                    for job in rx {
                        job(&mut conn);
                    }
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            })
            .map_err(|e| StoreError::Invalid(format!("cannot start the read thread: {e}")))?;
        ready_rx.recv().map_err(|_| StoreError::Closed)??;
        Ok(Reader {
            tx: Mutex::new(Some(tx)),
            thread: Some(thread),
        })
    }

    /// Runs `f` on the read thread and waits for its answer.
    fn call<T: Send + 'static>(
        &self,
        f: impl FnOnce(&mut Conn) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        let (done, answer) = mpsc::sync_channel(1);
        let job: ReadJob = Box::new(move |conn| {
            let _ = done.send(f(conn));
        });
        let sent = match &*self.tx.lock().unwrap_or_else(|p| p.into_inner()) {
            Some(tx) => tx.send(job).is_ok(),
            None => false,
        };
        if !sent {
            return Err(StoreError::Closed);
        }
        answer.recv().map_err(|_| StoreError::Closed)?
    }
}

impl Drop for Reader {
    fn drop(&mut self) {
        drop(self.tx.lock().unwrap_or_else(|p| p.into_inner()).take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl std::fmt::Debug for PgStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PgStore")
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl Drop for PgStore {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

fn migrate(client: &mut Client) -> Result<(), StoreError> {
    let mut tx = client.transaction()?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS microswim_schema (
             version    integer PRIMARY KEY,
             applied_at timestamptz NOT NULL DEFAULT now()
         )",
    )?;
    let found: Option<i32> = tx
        .query_one("SELECT max(version) FROM microswim_schema", &[])?
        .get(0);
    let found = found.unwrap_or(0);
    if found > schema_version() {
        return Err(StoreError::UnknownSchema {
            found: found.into(),
            supported: schema_version().into(),
        });
    }
    for (version, sql) in MIGRATIONS.iter().filter(|(v, _)| *v > found) {
        tx.batch_execute(sql)?;
        tx.execute(
            "INSERT INTO microswim_schema (version) VALUES ($1)",
            &[version],
        )?;
        tracing::info!(version, "PostgreSQL store: migration applied");
    }
    tx.commit()?;
    Ok(())
}

/// The writer's prepared statements.
struct Statements {
    create: Statement,
    /// Advances an open session's `next_seq` from the expected value: the append's guard.
    advance: Statement,
    insert_chunk: Statement,
    /// [`Statements::advance`] for many sessions at once (arrays of id, expected, next, last t).
    advance_many: Statement,
    /// [`Statements::insert_chunk`] for many chunks at once.
    insert_chunks: Statement,
    /// Counts an event of an open session whose frame count is the event's `at_seq`.
    count_event: Statement,
    insert_event: Statement,
    close: Statement,
    delete: Statement,
    /// Why a guarded write changed nothing: the session's `next_seq`, closed flag and owner.
    state: Statement,
    /// The replica whose writes these are (the guards refuse writes to another's sessions).
    owner: Ownership,
}

impl Statements {
    fn prepare(c: &mut Client, owner: &Ownership) -> Result<Statements, StoreError> {
        Ok(Statements {
            owner: owner.clone(),
            // The creating replica owns the new session, its lease free: the replica the
            // session's next request reaches takes it at once (creation requests carry no id
            // the proxy could hash on, so they land anywhere).
            create: c.prepare(
                "INSERT INTO sessions (id, config_json, created_at_ms, owner)
                 VALUES ($1, $2, $3, $4)
                 ON CONFLICT (id) DO NOTHING",
            )?,
            advance: c.prepare(
                "UPDATE sessions SET next_seq = $3, last_t = $4
                 WHERE id = $1 AND next_seq = $2 AND closed_at_ms IS NULL
                   AND (owner IS NULL OR owner = $5) RETURNING sid",
            )?,
            insert_chunk: c.prepare(
                "INSERT INTO frame_chunks (sid, first_seq, last_seq, records) VALUES ($1, $2, $3, $4)",
            )?,
            advance_many: c.prepare(
                "UPDATE sessions s SET next_seq = i.next, last_t = i.last_t
                 FROM unnest($1::text[], $2::bigint[], $3::bigint[], $4::float8[])
                      AS i (id, first, next, last_t)
                 WHERE s.id = i.id AND s.next_seq = i.first AND s.closed_at_ms IS NULL
                   AND (s.owner IS NULL OR s.owner = $5)
                 RETURNING s.id, s.sid",
            )?,
            insert_chunks: c.prepare(
                "INSERT INTO frame_chunks (sid, first_seq, last_seq, records)
                 SELECT * FROM unnest($1::bigint[], $2::bigint[], $3::bigint[], $4::bytea[])",
            )?,
            count_event: c.prepare(
                "UPDATE sessions SET events = events + 1
                 WHERE id = $1 AND next_seq = $2 AND closed_at_ms IS NULL
                   AND (owner IS NULL OR owner = $3) RETURNING sid",
            )?,
            insert_event: c.prepare(
                "INSERT INTO events (sid, at_seq, kind, payload_json, at_ms) VALUES ($1, $2, $3, $4, $5)",
            )?,
            close: c.prepare(
                "UPDATE sessions SET closed_at_ms = COALESCE(closed_at_ms, $2), lease_until = NULL
                 WHERE id = $1 AND (owner IS NULL OR owner = $3 OR closed_at_ms IS NOT NULL)",
            )?,
            // A closed recording is anyone's to delete; an open session only its owner's.
            delete: c.prepare(
                "DELETE FROM sessions
                 WHERE id = $1 AND (owner IS NULL OR owner = $2 OR closed_at_ms IS NOT NULL)",
            )?,
            state: c.prepare(
                "SELECT next_seq, closed_at_ms IS NOT NULL, owner FROM sessions WHERE id = $1",
            )?,
        })
    }
}

/// The writer loop: returns when every handle is gone and the queue is drained.
fn run(mut conn: Conn, rx: Receiver<Op>, max_frames: usize, c: &Counters, owner: &Ownership) {
    let mut prepared: Option<Statements> = None;
    let mut buf = Vec::new();
    let mut group: Vec<(Write, Done)> = Vec::new();
    while let Ok(Op::Write(first, done)) = rx.recv() {
        let mut frames = first.frames();
        group.push((first, done));
        while frames < max_frames {
            match rx.try_recv() {
                Ok(Op::Write(w, done)) => {
                    frames += w.frames();
                    group.push((w, done));
                }
                Err(_) => break,
            }
        }
        let results = commit(&mut conn, &mut prepared, &group, &mut buf, owner);
        c.groups.fetch_add(1, Ordering::Relaxed);
        for ((w, done), r) in group.drain(..).zip(results) {
            match &r {
                Ok(()) => {
                    c.writes.fetch_add(1, Ordering::Relaxed);
                    if let Write::Append { frames, .. } = &w {
                        c.frames.fetch_add(frames.len() as u64, Ordering::Relaxed);
                    }
                }
                Err(_) => {
                    c.failed.fetch_add(1, Ordering::Relaxed);
                }
            }
            let _ = done.send(r);
        }
    }
}

/// Commits `group` in one transaction. If the transaction fails before its `COMMIT` was sent
/// (a write the database refused, a connection found dead), each write is tried again in a
/// transaction of its own on a working connection, so that only a failing write fails and a
/// dropped connection costs nothing. A failure of the `COMMIT` itself is not retried: the
/// server may have committed, so the group's writes answer the error (not acknowledged),
/// and a retried append would be refused for its `seq`. One result per write, in order.
fn commit(
    conn: &mut Conn,
    prepared: &mut Option<Statements>,
    group: &[(Write, Done)],
    buf: &mut Vec<u8>,
    owner: &Ownership,
) -> Vec<Result<(), StoreError>> {
    let all = || group.iter().map(|(w, _)| w);
    match commit_writes(conn, prepared, all(), buf, owner) {
        Ok(results) => results,
        Err(Failed::Before(_)) => all()
            .map(
                |w| match commit_writes(conn, prepared, std::iter::once(w), buf, owner) {
                    Ok(mut r) => r.pop().unwrap_or(Err(StoreError::Closed)),
                    Err(Failed::Before(e)) => Err(e),
                    Err(Failed::AtCommit(e)) => Err(StoreError::Postgres(e)),
                },
            )
            .collect(),
        Err(Failed::AtCommit(e)) => group
            .iter()
            .map(|_| Err(StoreError::Postgres(e.clone())))
            .collect(),
    }
}

/// How a group's transaction failed; nothing of it is acknowledged either way.
enum Failed {
    /// Before `COMMIT` was sent: nothing of it is stored.
    Before(StoreError),
    /// At `COMMIT`: the server may or may not have committed it.
    AtCommit(Arc<postgres::Error>),
}

/// One transaction over `writes`: `Ok` holds each write's outcome (a refusal is `Err` in it
/// and changed nothing). After any failure the connection is dropped (the next use opens a
/// new one): a session cut by the server is not always seen as closed at once.
fn commit_writes<'a>(
    conn: &mut Conn,
    prepared: &mut Option<Statements>,
    writes: impl Iterator<Item = &'a Write>,
    buf: &mut Vec<u8>,
    owner: &Ownership,
) -> Result<Vec<Result<(), StoreError>>, Failed> {
    let outcome = (|| {
        let client = conn.get().map_err(Failed::Before)?;
        if prepared.is_none() {
            *prepared = Some(Statements::prepare(client, owner).map_err(Failed::Before)?);
        }
        let st = prepared.as_ref().expect("prepared above");
        let mut tx = client.transaction().map_err(|e| Failed::Before(e.into()))?;
        let writes: Vec<&Write> = writes.collect();
        let mut results: Vec<Option<Result<(), StoreError>>> = Vec::new();
        results.resize_with(writes.len(), || None);
        // Runs of appends in bulk, other writes one by one, in order.
        let mut k = 0;
        while k < writes.len() {
            let end = (k..writes.len())
                .find(|&j| !matches!(writes[j], Write::Append { .. }))
                .unwrap_or(writes.len());
            if end > k {
                append_run(&mut tx, st, &writes[k..end], &mut results[k..end], buf)
                    .map_err(Failed::Before)?;
                k = end;
            } else {
                results[k] = Some(apply(&mut tx, st, writes[k], buf).map_err(Failed::Before)?);
                k += 1;
            }
        }
        tx.commit().map_err(|e| Failed::AtCommit(Arc::new(e)))?;
        Ok(results
            .into_iter()
            .map(|r| r.unwrap_or(Err(StoreError::Closed)))
            .collect())
    })();
    if outcome.is_err() {
        conn.client = None;
        *prepared = None;
    }
    outcome
}

/// A session's appends of one run that continue one another: stored as one chunk.
struct Chain {
    id: String,
    /// Indices of its writes in the run.
    writes: Vec<usize>,
    first: Seq,
    /// The seq after its last frame.
    next: Seq,
    last_t: f64,
}

/// Stores a run of appends with two statements in all (the guards of every session at once,
/// then every chunk), with the outcome one append at a time would have had: the appends of
/// a session that continue one another form a chain, guarded and stored together; an append
/// that does not continue its session's chain, and everything after it of that session, and
/// a chain whose guard refused it, go through [`apply`] one by one afterwards (rare:
/// refusals), in their order.
fn append_run(
    tx: &mut Transaction<'_>,
    st: &Statements,
    run: &[&Write],
    results: &mut [Option<Result<(), StoreError>>],
    buf: &mut Vec<u8>,
) -> Result<(), StoreError> {
    let mut chains: Vec<Chain> = Vec::new();
    let mut chain_of: std::collections::HashMap<&str, Option<usize>> = Default::default();
    let mut one_by_one: Vec<usize> = Vec::new();
    for (k, w) in run.iter().enumerate() {
        let Write::Append { id, frames } = w else {
            unreachable!("a run of appends")
        };
        let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
            chain_of.insert(id, None);
            one_by_one.push(k);
            continue;
        };
        if let Err(e) = check_seq(id, first.seq, frames) {
            results[k] = Some(Err(e));
            continue;
        }
        match chain_of.get(id.as_str()).copied() {
            None => {
                chain_of.insert(id, Some(chains.len()));
                chains.push(Chain {
                    id: id.clone(),
                    writes: vec![k],
                    first: first.seq,
                    next: last.seq.next(),
                    last_t: last.t,
                });
            }
            Some(Some(c)) if chains[c].next == first.seq => {
                let chain = &mut chains[c];
                chain.writes.push(k);
                chain.next = last.seq.next();
                chain.last_t = last.t;
            }
            Some(_) => {
                // Off the chain: this and the session's later appends, one by one.
                chain_of.insert(id, None);
                one_by_one.push(k);
            }
        }
    }
    if !chains.is_empty() {
        let ids: Vec<&str> = chains.iter().map(|c| c.id.as_str()).collect();
        let firsts = chains
            .iter()
            .map(|c| to_i64(c.first))
            .collect::<Result<Vec<_>, _>>()?;
        let nexts = chains
            .iter()
            .map(|c| to_i64(c.next))
            .collect::<Result<Vec<_>, _>>()?;
        let last_ts: Vec<f64> = chains.iter().map(|c| c.last_t).collect();
        let advanced = tx.query(
            &st.advance_many,
            &[&ids, &firsts, &nexts, &last_ts, &st.owner.replica.as_str()],
        )?;
        let sid_of: std::collections::HashMap<&str, i64> = advanced
            .iter()
            .map(|r| (r.get::<_, &str>(0), r.get::<_, i64>(1)))
            .collect();
        let (mut sids, mut chunk_firsts, mut chunk_lasts, mut records) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut refused: Vec<usize> = Vec::new();
        for (c, chain) in chains.iter().enumerate() {
            match sid_of.get(chain.id.as_str()) {
                Some(&sid) => {
                    buf.clear();
                    for &k in &chain.writes {
                        if let Write::Append { frames, .. } = run[k] {
                            frame_log::encode_batch(buf, RECORD_SID, frames);
                        }
                        results[k] = Some(Ok(()));
                    }
                    sids.push(sid);
                    chunk_firsts.push(firsts[c]);
                    chunk_lasts.push(nexts[c] - 1);
                    records.push(buf.clone());
                }
                None => refused.extend(&chain.writes),
            }
        }
        if !sids.is_empty() {
            tx.execute(
                &st.insert_chunks,
                &[&sids, &chunk_firsts, &chunk_lasts, &records],
            )?;
        }
        one_by_one.extend(refused);
    }
    one_by_one.sort_unstable();
    for k in one_by_one {
        results[k] = Some(apply(tx, st, run[k], buf)?);
    }
    Ok(())
}

/// Performs one write: `Ok(Err(refusal))` when a guard refused it (nothing changed).
fn apply(
    tx: &mut Transaction<'_>,
    st: &Statements,
    w: &Write,
    buf: &mut Vec<u8>,
) -> Result<Result<(), StoreError>, StoreError> {
    match w {
        Write::Create {
            id,
            config_json,
            created_at_ms,
        } => {
            let n = tx.execute(
                &st.create,
                &[id, config_json, created_at_ms, &st.owner.replica.as_str()],
            )?;
            Ok(if n == 1 {
                Ok(())
            } else {
                Err(StoreError::SessionExists(id.clone()))
            })
        }
        Write::Append { id, frames } => {
            let first = frames.first().map_or(Seq::FIRST, |f| f.seq);
            if let Err(e) = check_seq(id, first, frames) {
                return Ok(Err(e));
            }
            let Some(last) = frames.last() else {
                return refusal(tx, st, id, None);
            };
            let next = to_i64(last.seq.next())?;
            let advanced = tx.query_opt(
                &st.advance,
                &[
                    id,
                    &to_i64(first)?,
                    &next,
                    &last.t,
                    &st.owner.replica.as_str(),
                ],
            )?;
            let Some(row) = advanced else {
                return refusal(tx, st, id, Some(first));
            };
            let sid: i64 = row.get(0);
            buf.clear();
            frame_log::encode_batch(buf, RECORD_SID, frames);
            tx.execute(
                &st.insert_chunk,
                &[&sid, &to_i64(first)?, &to_i64(last.seq)?, &buf.as_slice()],
            )?;
            Ok(Ok(()))
        }
        Write::Event { id, event } => {
            let at = to_i64(event.at_seq)?;
            let Some(row) =
                tx.query_opt(&st.count_event, &[id, &at, &st.owner.replica.as_str()])?
            else {
                return refusal(tx, st, id, Some(event.at_seq));
            };
            let sid: i64 = row.get(0);
            tx.execute(
                &st.insert_event,
                &[&sid, &at, &event.kind, &event.payload_json, &event.at_ms],
            )?;
            Ok(Ok(()))
        }
        Write::Close { id, at_ms } => {
            match tx.execute(&st.close, &[id, at_ms, &st.owner.replica.as_str()])? {
                0 => refusal(tx, st, id, None),
                _ => Ok(Ok(())),
            }
        }
        Write::Delete { id } => match tx.execute(&st.delete, &[id, &st.owner.replica.as_str()])? {
            0 => refusal(tx, st, id, None),
            _ => Ok(Ok(())),
        },
    }
}

/// Why a guarded write to session `id` changed nothing; `got` is the seq it supplied
/// (`None`: it only needed the session open).
fn refusal(
    tx: &mut Transaction<'_>,
    st: &Statements,
    id: &str,
    got: Option<Seq>,
) -> Result<Result<(), StoreError>, StoreError> {
    let Some(row) = tx.query_opt(&st.state, &[&id])? else {
        return Ok(Err(StoreError::UnknownSession(id.to_string())));
    };
    let (next, closed, owner): (i64, bool, Option<String>) = (row.get(0), row.get(1), row.get(2));
    if closed {
        return Ok(Err(StoreError::SessionClosed(id.to_string())));
    }
    if let Some(owner) = owner.filter(|o| o != st.owner.replica.as_str()) {
        return Ok(Err(StoreError::NotOwner {
            id: id.to_string(),
            owner,
        }));
    }
    let expected = Seq(next as u64);
    Ok(match got {
        Some(got) if got != expected => Err(StoreError::Seq {
            id: id.to_string(),
            expected,
            got,
        }),
        _ => Ok(()),
    })
}

const JOB_COLUMNS: &str = "SELECT id, tenant, kind, name, request_json, status, state,
     cancel_requested, owner, attempts, created_at_ms FROM jobs";

fn job_row(r: &postgres::Row) -> JobRow {
    JobRow {
        id: r.get(0),
        tenant: r.get(1),
        kind: r.get(2),
        name: r.get(3),
        request_json: r.get(4),
        status: r.get::<_, postgres::types::Json<serde_json::Value>>(5).0,
        state: r.get(6),
        cancel_requested: r.get(7),
        owner: r.get(8),
        attempts: r.get(9),
        created_at_ms: r.get(10),
    }
}

fn to_i64(s: Seq) -> Result<i64, StoreError> {
    i64::try_from(s.0).map_err(|_| StoreError::Invalid(format!("seq {s} beyond the store's range")))
}

fn sessions(
    c: &mut impl postgres::GenericClient,
    id: Option<&str>,
) -> Result<Vec<SessionRow>, StoreError> {
    let rows = c.query(
        "SELECT id, config_json, created_at_ms, next_seq, last_t, closed_at_ms, events
         FROM sessions WHERE $1::text IS NULL OR id = $1 ORDER BY id",
        &[&id],
    )?;
    Ok(rows
        .iter()
        .map(|r| SessionRow {
            id: r.get(0),
            config_json: r.get(1),
            created_at_ms: r.get(2),
            frames: r.get::<_, i64>(3) as u64,
            last_t: r.get(4),
            closed_at_ms: r.get(5),
            events: r.get::<_, i64>(6) as u64,
        })
        .collect())
}

/// A read-only `REPEATABLE READ` transaction: its reads see one snapshot.
fn snapshot(c: &mut Client) -> Result<Transaction<'_>, StoreError> {
    Ok(c.build_transaction()
        .isolation_level(IsolationLevel::RepeatableRead)
        .read_only(true)
        .start()?)
}

fn sid_of(c: &mut impl postgres::GenericClient, id: &str) -> Result<i64, StoreError> {
    c.query_opt("SELECT sid FROM sessions WHERE id = $1", &[&id])?
        .map(|r| r.get(0))
        .ok_or_else(|| StoreError::UnknownSession(id.to_string()))
}

fn frames(
    c: &mut impl postgres::GenericClient,
    id: &str,
    sid: i64,
) -> Result<Vec<FrameRecord>, StoreError> {
    let rows = c.query(
        "SELECT first_seq, records FROM frame_chunks WHERE sid = $1 ORDER BY first_seq",
        &[&sid],
    )?;
    let mut out = Vec::new();
    for r in &rows {
        let first: i64 = r.get(0);
        let records: &[u8] = r.get(1);
        frame_log::decode_chunk(records, RECORD_SID, &mut out).ok_or_else(|| {
            StoreError::Invalid(format!(
                "the stored frames of session `{id}` from seq {first} are damaged"
            ))
        })?;
    }
    Ok(out)
}

fn events(c: &mut impl postgres::GenericClient, sid: i64) -> Result<Vec<EventRecord>, StoreError> {
    let rows = c.query(
        "SELECT at_seq, kind, payload_json, at_ms FROM events WHERE sid = $1 ORDER BY eid",
        &[&sid],
    )?;
    Ok(rows
        .iter()
        .map(|r| EventRecord {
            at_seq: Seq(r.get::<_, i64>(0) as u64),
            kind: r.get(1),
            payload_json: r.get(2),
            at_ms: r.get(3),
        })
        .collect())
}

fn list_keys(c: &mut Client) -> Result<Vec<KeyRecord>, StoreError> {
    let rows = c.query(
        "SELECT id, tenant, role, secret_sha256, label, created_at_ms, revoked_at_ms
         FROM api_keys ORDER BY id",
        &[],
    )?;
    let mut out = Vec::with_capacity(rows.len());
    for r in &rows {
        let id: &str = r.get(0);
        let bad = |what: &str| StoreError::Invalid(format!("api_keys row `{id}`: bad {what}"));
        let hash: [u8; 32] = r.get::<_, &[u8]>(3).try_into().map_err(|_| bad("hash"))?;
        out.push(KeyRecord {
            id: id.parse().map_err(|_| bad("id"))?,
            tenant: r
                .get::<_, &str>(1)
                .parse::<TenantId>()
                .map_err(|_| bad("tenant"))?,
            role: r
                .get::<_, &str>(2)
                .parse::<Role>()
                .map_err(|_| bad("role"))?,
            hash: SecretHash(hash),
            label: r.get(4),
            created_at_ms: r.get(5),
            revoked_at_ms: r.get(6),
        });
    }
    Ok(out)
}

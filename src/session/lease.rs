//! Which replica serves a session (PostgreSQL store): a lease in the session's row.
//!
//! Replicas share one PostgreSQL store behind a proxy that sends every request for a session
//! to the same replica (consistent hash of the session id, `deploy/nginx/`). The replica that
//! serves a session holds its lease (`owner`, `lease_until` by the server's clock); the
//! store refuses every write to the session from any other replica
//! ([`StoreError::NotOwner`]), so two replicas can never both extend one history.
//!
//! - **Creating**: the creating replica owns the new session with its lease free, so the
//!   replica its next request reaches (the proxy hashes on the id, which the creation request
//!   did not carry) takes it at once; on the creator that costs one statement, elsewhere one
//!   replay of an empty record.
//! - **Serving**: a request for a session whose lease this replica holds is served from
//!   memory with no store round trip ([`Session::holds_lease`] by the local clock, set 10 %
//!   short of the store's expiry).
//! - **Taking over** ([`serve_here`]): otherwise the replica takes the lease when it is free
//!   (never held, released, or expired) and, unless nobody else held it since this replica
//!   did, rebuilds the session from its record by replay (bit-identical to the run that
//!   recorded it) before answering. While another replica holds it, the request waits, and
//!   the holder is asked to hand it over: it does at its next renewal unless it served the
//!   session within the last two renewal periods. So a session moves to the replica the
//!   proxy now sends its requests to (a ring change), and a dead replica's sessions move once
//!   its leases expire (`lease_secs`). A request that waited
//!   `lease_secs` + 0.5 s is answered 503 `session-moving` with `Retry-After`.
//!   *Why takeover rather than forwarding*: the proxy already sends a session's traffic to
//!   one replica; forwarding would add a second hop (and a WebSocket relay) for the rare
//!   request that meets a stale ring, where taking over costs one replay.
//! - **Renewal** ([`renew`], every quarter lease): the leases of the sessions used within
//!   the last lease period, or streaming, are extended in one statement; a session missing
//!   from the answer was taken by another replica: its copy here is fenced and dropped.
//!   Idle sessions' leases lapse; their next request takes the lease again (one statement).
//!   Copies here of sessions whose lease is not held are checked in the same pass: those
//!   another replica owns now (or closed, or deleted) are dropped.
//! - **Shutdown** ([`release_all`]): every lease is released, so the next replica asked
//!   takes the sessions at once.

use std::sync::Arc;
use std::time::Duration;

use super::{Registry, Session, now_ms};
use crate::ids::SessionId;
use crate::metrics::Metrics;
use crate::store::{LeaseGrant, Store, StoreError};

/// Why [`serve_here`] could not serve a session.
#[derive(Debug, thiserror::Error)]
pub enum LeaseError {
    /// Another replica holds the lease and did not hand it over in time.
    #[error(
        "session `{id}` is served by replica `{owner}`; it moves here once that replica hands it over or its lease expires"
    )]
    Moving {
        /// Session id.
        id: SessionId,
        /// The replica holding it.
        owner: String,
        /// Until its lease expires, at most.
        retry_after: Duration,
    },
    /// The store could not be asked.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The record could not be replayed.
    #[error("session `{id}` could not be rebuilt from its record: {reason}")]
    Rebuild {
        /// Session id.
        id: SessionId,
        /// Why.
        reason: String,
    },
    /// This replica holds its maximum of sessions.
    #[error("this replica holds its maximum of {max} sessions")]
    Full {
        /// The cap.
        max: usize,
    },
}

/// The local lease expiry for a lease the store granted at or after `granted` ([`now_ms`]).
fn local_expiry(granted: u64, lease: Duration) -> u64 {
    granted + (lease.as_millis() as u64) * 9 / 10
}

/// Runs a blocking store call off the async workers (a worker that panicked reads as a
/// closed store).
pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, StoreError> + Send + 'static,
) -> Result<T, StoreError> {
    tokio::task::spawn_blocking(f)
        .await
        .unwrap_or(Err(StoreError::Closed))
}

/// The session `id` served by this replica: from memory when it holds the lease, else after
/// taking the lease (and rebuilding the session from the store if another replica served it
/// meanwhile). `Ok(None)`: no such open session. Without a PostgreSQL store this is the
/// registry's lookup.
pub async fn serve_here(
    registry: &Registry,
    id: SessionId,
    metrics: &Metrics,
) -> Result<Option<Arc<Session>>, LeaseError> {
    let local = registry.get(&id);
    let Some(store) = registry.store().filter(|s| s.postgres().is_some()) else {
        return Ok(local);
    };
    if let Some(s) = &local
        && s.holds_lease(now_ms())
    {
        return Ok(local);
    }
    let lease = postgres(store).ownership().lease;
    let started = tokio::time::Instant::now();
    let deadline = started + lease + Duration::from_millis(500);
    loop {
        let granted = now_ms();
        let key = id.as_str().to_string();
        let st = Arc::clone(store);
        let grant = blocking(move || postgres(&st).acquire_lease(&key)).await?;
        match grant {
            LeaseGrant::Acquired { previous } => {
                let me = postgres(store).ownership().replica.as_str();
                if previous.as_deref() == Some(me)
                    && let Some(s) = local.as_ref().filter(|s| !s.is_fenced() && !s.is_broken())
                {
                    s.set_lease_until(local_expiry(granted, lease));
                    return Ok(Some(Arc::clone(s)));
                }
                let st = Arc::clone(store);
                let rebuilt = tokio::task::spawn_blocking(move || {
                    super::durable::rebuild_stored(&st, id.as_str())
                })
                .await
                .unwrap_or_else(|e| Err(e.to_string()))
                .map_err(|reason| LeaseError::Rebuild { id, reason })?;
                rebuilt.set_lease_until(local_expiry(granted, lease));
                let frames = rebuilt.snapshot().frames;
                let session = registry.replace(rebuilt).ok_or(LeaseError::Full {
                    max: registry.max(),
                })?;
                session.touch();
                metrics.session_leases.with_label_values(&["taken"]).inc();
                tracing::info!(session = %id, previous = previous.as_deref().unwrap_or(""), frames,
                    waited_ms = started.elapsed().as_millis() as u64, "session taken over: rebuilt from the store");
                return Ok(Some(session));
            }
            LeaseGrant::Held { owner, remaining } => {
                let now = tokio::time::Instant::now();
                if now >= deadline {
                    return Err(LeaseError::Moving {
                        id,
                        owner,
                        retry_after: remaining.max(Duration::from_secs(1)),
                    });
                }
                // Poll: the holder may hand it over before its lease expires.
                let wait = remaining
                    .saturating_add(Duration::from_millis(5))
                    .min(Duration::from_millis(100));
                tokio::time::sleep(wait.min(deadline - now)).await;
            }
            LeaseGrant::Missing => {
                if let Some(s) = local {
                    registry.drop_stale(&s);
                }
                return Ok(None);
            }
        }
    }
}

fn postgres(store: &Store) -> &crate::store::PgStore {
    store
        .postgres()
        .expect("serve_here checked the store is PostgreSQL")
}

/// How often [`renew`] runs for a lease of `lease`.
pub fn renewal_period(lease: Duration) -> Duration {
    (lease / 4).max(Duration::from_millis(50))
}

/// One renewal pass (blocking; every [`renewal_period`]): extends the leases of the sessions
/// used within the last lease period or streaming; hands over those another replica asked
/// for that were not used for two periods; fences and drops the copies another replica took.
pub fn renew(registry: &Registry, metrics: &Metrics) -> Result<(), StoreError> {
    let Some(store) = registry.store() else {
        return Ok(());
    };
    let Some(pg) = store.postgres() else {
        return Ok(());
    };
    let lease = pg.ownership().lease;
    let period = renewal_period(lease);
    let now = now_ms();
    let idle_ms = |s: &Session| (s.idle_secs() * 1e3) as u64;
    let held_or_not: Vec<Arc<Session>> = registry.list();
    drop_stale(registry, pg, metrics, &held_or_not, now)?;
    let active: Vec<Arc<Session>> = held_or_not
        .into_iter()
        // Streams (never handed over), and leases still held by the local clock and used: a
        // lapsed or handed-over one is taken again by the next request (renewing it could
        // extend a lease already handed over). A stream whose renewal failed once is retried.
        .filter(|s| {
            !s.is_fenced()
                && (s.is_streaming()
                    || (s.holds_lease(now) && idle_ms(s) < lease.as_millis() as u64))
        })
        .collect();
    if active.is_empty() {
        return Ok(());
    }
    let ids: Vec<String> = active.iter().map(|s| s.id().to_string()).collect();
    let renewed = pg.renew_leases(ids)?;
    let held: std::collections::HashMap<&str, bool> =
        renewed.iter().map(|(id, w)| (id.as_str(), *w)).collect();
    let mut hand_over = Vec::new();
    for s in &active {
        match held.get(s.id().as_str()) {
            None => {
                // Another replica took it (or it was closed there): this copy is stale.
                registry.drop_stale(s);
                metrics.session_leases.with_label_values(&["lost"]).inc();
                tracing::info!(session = %s.id(), "session lease lost to another replica; copy dropped");
            }
            Some(&wanted)
                if wanted && !s.is_streaming() && idle_ms(s) >= 2 * period.as_millis() as u64 =>
            {
                hand_over.push(Arc::clone(s));
            }
            Some(_) => s.set_lease_until(local_expiry(now, lease)),
        }
    }
    if !hand_over.is_empty() {
        // Forget the lease locally before releasing it: no request is served from this copy
        // once another replica may hold it.
        for s in &hand_over {
            s.set_lease_until(0);
        }
        pg.release_leases(hand_over.iter().map(|s| s.id().to_string()).collect())?;
        for s in &hand_over {
            metrics
                .session_leases
                .with_label_values(&["handed_over"])
                .inc();
            tracing::info!(session = %s.id(), "session handed over to the replica that asked for it");
        }
    }
    Ok(())
}

/// Drops the copies among `sessions` whose lease this replica does not hold and that another
/// replica owns now (or that are closed or deleted): they are stale, and the store has them.
fn drop_stale(
    registry: &Registry,
    pg: &crate::store::PgStore,
    metrics: &Metrics,
    sessions: &[Arc<Session>],
    now: u64,
) -> Result<(), StoreError> {
    let idle: Vec<String> = sessions
        .iter()
        .filter(|s| !s.holds_lease(now) && !s.is_streaming())
        .map(|s| s.id().to_string())
        .collect();
    if idle.is_empty() {
        return Ok(());
    }
    for id in pg.not_owned(idle)? {
        if let Some(s) = id.parse().ok().and_then(|id| registry.peek(&id)) {
            if s.holds_lease(now_ms()) {
                continue; // taken back by a request meanwhile
            }
            registry.drop_stale(&s);
            metrics.session_leases.with_label_values(&["lost"]).inc();
            tracing::info!(session = %s.id(), "copy of a session another replica serves dropped");
        }
    }
    Ok(())
}

/// Releases every lease this replica holds (shutdown), so the next replica asked takes the
/// sessions without waiting for them to expire.
pub fn release_all(registry: &Registry) -> Result<u64, StoreError> {
    let Some(pg) = registry.store().and_then(|s| s.postgres()) else {
        return Ok(0);
    };
    let sessions = registry.list();
    for s in &sessions {
        s.set_lease_until(0);
    }
    let ids: Vec<String> = sessions.iter().map(|s| s.id().to_string()).collect();
    if ids.is_empty() {
        return Ok(0);
    }
    pg.release_leases(ids)
}

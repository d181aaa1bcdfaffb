//! The session registry: a capped map of live sessions with idle expiry.
//!
//! Lookups take a read lock just long enough to clone an `Arc`; creation checks the cap and
//! inserts under one write lock, so the cap can never be overshot. A session expires when no
//! request touched it for the TTL and no stream is attached; [`Registry::reap`] removes expired
//! sessions (run periodically by the app) and lookups treat them as gone right away.

use std::collections::HashMap;
use std::sync::{Arc, PoisonError, RwLock};
use std::time::Duration;

use crate::ids::SessionId;

use super::{Session, SessionError, SessionSpec, now_ms};
use crate::auth::TenantId;
use crate::metrics::Metrics;
use crate::store::{Ack, Store, unix_ms_now};

/// Why a session could not be created.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CreateError {
    /// The cap is reached.
    #[error("the service holds its maximum of {max} sessions")]
    Full {
        /// The cap.
        max: usize,
    },
    /// The tenant holds its maximum of sessions.
    #[error("tenant `{tenant}` holds its maximum of {max} sessions")]
    TenantFull {
        /// The tenant.
        tenant: TenantId,
        /// Its cap.
        max: usize,
    },
    /// The estimator or controller refused the configuration.
    #[error(transparent)]
    Build(#[from] SessionError),
}

/// Live sessions.
#[derive(Debug)]
pub struct Registry {
    sessions: RwLock<HashMap<SessionId, Arc<Session>>>,
    max: usize,
    ttl_ms: u64,
    metrics: Metrics,
    store: Option<Arc<Store>>,
}

impl Registry {
    /// An empty registry holding at most `max` sessions that expire after `ttl` idle.
    pub fn new(max: usize, ttl: Duration, metrics: Metrics) -> Self {
        metrics.sessions_max.set(max as i64);
        metrics.sessions_active.set(0);
        Registry {
            sessions: RwLock::new(HashMap::new()),
            max,
            ttl_ms: ttl.as_millis().max(1) as u64,
            metrics,
            store: None,
        }
    }

    /// New sessions record to `store`; removed and expired ones are closed in it.
    pub fn with_store(mut self, store: Arc<Store>) -> Self {
        self.store = Some(store);
        self
    }

    /// The store sessions record to.
    pub fn store(&self) -> Option<&Arc<Store>> {
        self.store.as_ref()
    }

    /// Registers a session rebuilt from the store (startup); `false` when the cap is reached.
    pub fn insert_restored(&self, session: Session) -> bool {
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        if map.len() >= self.max {
            return false;
        }
        map.insert(session.id(), Arc::new(session));
        self.metrics.sessions_active.set(map.len() as i64);
        true
    }

    /// Registers a session rebuilt from the store in place of this replica's stale copy, if
    /// any (whose streams are told to close); `None` when it is new here and the cap is
    /// reached.
    pub fn replace(&self, session: Session) -> Option<Arc<Session>> {
        let session = Arc::new(session);
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        if !map.contains_key(&session.id()) && map.len() >= self.max {
            return None;
        }
        if let Some(old) = map.insert(session.id(), Arc::clone(&session)) {
            old.fence();
        }
        self.metrics.sessions_active.set(map.len() as i64);
        Some(session)
    }

    /// Forgets `copy` of a session another replica serves now (not closing its record: it is
    /// not this replica's to close), unless the registry holds a newer copy by then; its
    /// streams are told to close (code 1012: reconnect).
    pub fn drop_stale(&self, copy: &Arc<Session>) {
        copy.fence();
        let same = |s: &Session| std::ptr::eq(s, Arc::as_ptr(copy));
        self.remove_if(&copy.id(), same);
    }

    /// The session `id` if held here, not marked as used, expired or not (lease upkeep).
    pub fn peek(&self, id: &SessionId) -> Option<Arc<Session>> {
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .get(id)
            .cloned()
    }

    /// Forgets a session whose creation could not be recorded (it never existed durably).
    pub fn discard(&self, id: &SessionId) {
        self.remove_if(id, |_| true);
    }

    /// The cap.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Number of sessions held (expired ones included until reaped).
    pub fn len(&self) -> usize {
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// True when no session is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Builds and registers a session of `tenant`, which may hold at most `tenant_max`.
    pub fn create(
        &self,
        spec: SessionSpec,
        tenant: &TenantId,
        tenant_max: usize,
    ) -> Result<Arc<Session>, CreateError> {
        if self.len() >= self.max {
            // Cheap early refusal before building an estimator; re-checked under the lock.
            self.reap();
        }
        let mut session = Session::new(SessionId::random(), spec)?.with_tenant(tenant.clone());
        if let Some(store) = &self.store {
            session = session.with_store(Arc::clone(store));
        }
        let session = Arc::new(session);
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        if map.len() >= self.max {
            drop(map);
            self.metrics.sessions_rejected.inc();
            return Err(CreateError::Full { max: self.max });
        }
        let now = now_ms();
        let held = map
            .values()
            .filter(|s| s.tenant() == tenant && !self.expired(s, now))
            .count();
        if held >= tenant_max {
            drop(map);
            self.metrics.sessions_rejected.inc();
            return Err(CreateError::TenantFull {
                tenant: tenant.clone(),
                max: tenant_max,
            });
        }
        map.insert(session.id(), Arc::clone(&session));
        self.metrics.sessions_active.set(map.len() as i64);
        Ok(session)
    }

    /// The live session `id`, marked as used.
    pub fn get(&self, id: &SessionId) -> Option<Arc<Session>> {
        let s = self
            .sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .get(id)
            .cloned()?;
        if self.expired(&s, now_ms()) {
            if let Some(s) = self.take_if(id, |s| self.expired(s, now_ms()))
                && let Some(ack) = self.close_record(&s)
            {
                log_failure(ack, *id);
            }
            return None;
        }
        s.touch();
        Some(s)
    }

    /// Removes `id`; its streams are told to close, and its record is closed in the store
    /// (kept for export; the returned write says when that is durable).
    pub fn remove(&self, id: &SessionId) -> Option<(Arc<Session>, Option<Ack>)> {
        let s = self.get(id)?;
        self.remove_if(id, |_| true);
        let ack = self.close_record(&s);
        Some((s, ack))
    }

    fn close_record(&self, s: &Session) -> Option<Ack> {
        self.store
            .as_ref()
            .map(|st| st.close_session(s.id().as_str(), unix_ms_now()))
    }

    /// All live sessions (unordered).
    pub fn list(&self) -> Vec<Arc<Session>> {
        let now = now_ms();
        self.sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .values()
            .filter(|s| !self.expired(s, now))
            .cloned()
            .collect()
    }

    /// Removes expired sessions; returns how many.
    pub fn reap(&self) -> usize {
        let now = now_ms();
        let expired: Vec<SessionId> = self
            .sessions
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .values()
            .filter(|s| self.expired(s, now))
            .map(|s| s.id())
            .collect();
        let mut n = 0;
        for id in &expired {
            if let Some(s) = self.take_if(id, |s| self.expired(s, now)) {
                tracing::info!(session = %id, "session expired");
                if let Some(ack) = self.close_record(&s) {
                    log_failure(ack, *id);
                }
                n += 1;
            }
        }
        n
    }

    /// Drops every session (shutdown).
    pub fn clear(&self) {
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        for s in map.values() {
            s.closed().cancel();
        }
        map.clear();
        self.metrics.sessions_active.set(0);
    }

    fn expired(&self, s: &Session, now: u64) -> bool {
        !s.is_streaming()
            && now.saturating_sub(s.last_seen_ms.load(std::sync::atomic::Ordering::Relaxed))
                > self.ttl_ms
    }

    fn remove_if(&self, id: &SessionId, pred: impl Fn(&Session) -> bool) -> bool {
        self.take_if(id, pred).is_some()
    }

    fn take_if(&self, id: &SessionId, pred: impl Fn(&Session) -> bool) -> Option<Arc<Session>> {
        let mut map = self
            .sessions
            .write()
            .unwrap_or_else(PoisonError::into_inner);
        let removed = match map.get(id) {
            Some(s) if pred(s) => map.remove(id),
            _ => None,
        };
        self.metrics.sessions_active.set(map.len() as i64);
        drop(map);
        if let Some(s) = &removed {
            s.closed().cancel();
        }
        removed
    }
}

/// Logs a failed close of an expired session's record (in the background when inside a
/// runtime; the write itself is queued either way).
fn log_failure(ack: Ack, id: SessionId) {
    if let Ok(rt) = tokio::runtime::Handle::try_current() {
        rt.spawn(async move {
            match ack.await {
                Ok(()) => {}
                // A stale copy: the replica serving the session now closes it when it expires.
                Err(crate::store::StoreError::NotOwner { owner, .. }) => {
                    tracing::debug!(session = %id, owner = %owner, "expired copy of a session another replica serves dropped");
                }
                Err(e) => {
                    tracing::error!(session = %id, error = %e, "closing the expired session's record failed");
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimate::{EstimatorConfig, InitialState};
    use crate::model::{Preset, SwimmerParams};
    use crate::store::Store;

    fn spec() -> SessionSpec {
        SessionSpec {
            preset: Preset::Default,
            params: SwimmerParams::default_preset(),
            estimator: EstimatorConfig::default(),
            initial: InitialState::default(),
            robust: crate::estimate::robust::RobustConfig::default(),
            limits: Default::default(),
            controller: None,
        }
    }

    /// A session of the default tenant, no tenant cap.
    fn create(r: &Registry) -> Arc<Session> {
        r.create(spec(), &TenantId::default_tenant(), usize::MAX)
            .unwrap()
    }

    #[test]
    fn cap_and_removal() {
        let m = Metrics::new().unwrap();
        let r = Registry::new(2, Duration::from_secs(60), m.clone());
        let a = create(&r);
        r.create(spec(), &TenantId::default_tenant(), usize::MAX)
            .unwrap();
        assert!(matches!(
            r.create(spec(), &TenantId::default_tenant(), usize::MAX),
            Err(CreateError::Full { max: 2 })
        ));
        assert_eq!(m.sessions_rejected.get(), 1);
        assert_eq!(m.sessions_active.get(), 2);
        assert!(r.remove(&a.id()).is_some());
        assert!(a.closed().is_cancelled());
        assert!(r.get(&a.id()).is_none());
        r.create(spec(), &TenantId::default_tenant(), usize::MAX)
            .unwrap();
        assert_eq!(r.len(), 2);
    }

    #[test]
    fn idle_sessions_expire_unless_streaming() {
        let m = Metrics::new().unwrap();
        let r = Registry::new(8, Duration::from_millis(30), m);
        let a = create(&r);
        let b = create(&r);
        let _g = b.attach_stream().unwrap();
        std::thread::sleep(Duration::from_millis(60));
        assert_eq!(r.reap(), 1);
        assert!(r.get(&a.id()).is_none());
        assert!(r.get(&b.id()).is_some());
    }

    /// Removed and expired sessions close their records (kept, readable); the in-memory
    /// store answers synchronously enough for `wait`.
    #[test]
    fn removal_and_expiry_close_the_record() {
        let m = Metrics::new().unwrap();
        let store = Arc::new(Store::in_memory().unwrap());
        let r = Registry::new(8, Duration::from_millis(30), m).with_store(Arc::clone(&store));
        let a = create(&r);
        let b = create(&r);
        for s in [&a, &b] {
            store
                .create_session(s.id().as_str(), "{}", 0)
                .wait()
                .unwrap();
        }
        assert!(
            a.store().is_some(),
            "new sessions record to the registry's store"
        );
        let (_, ack) = r.remove(&a.id()).unwrap();
        ack.unwrap().wait().unwrap();
        std::thread::sleep(Duration::from_millis(60));
        assert_eq!(r.reap(), 1);
        // The expiry's close is queued behind nothing else: a read after it sees it.
        let rows = store.list_sessions().unwrap();
        assert_eq!(rows.len(), 2, "records stay");
        assert!(
            rows.iter().all(|row| row.closed_at_ms.is_some()),
            "{rows:?}"
        );
    }
}

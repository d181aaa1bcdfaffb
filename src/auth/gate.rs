//! The access policy of one request: who it is (key or ticket), whether its role may do it,
//! and whether its tenant or address is over its rate. No I/O and no HTTP types: the API's
//! middleware passes what it read off the request.

use std::net::{IpAddr, SocketAddr};
use std::sync::{PoisonError, RwLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::{
    AuthError, KeyRecord, KeySet, Principal, RateLimiter, RetryAfter, Role, TenantId, TicketBook,
};

/// The configured authentication mode (`auth` in the service configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AuthMode {
    /// `Required`, or open on a loopback address without keys.
    Auto,
    /// Every `/v1` request carries a valid key.
    Required,
    /// Open: every caller is an admin of the default tenant.
    Off,
}

/// What the service enforces, decided once at start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Nobody is asked for a key.
    Open,
    /// Every `/v1` request (and `/metrics`) needs a key or a ticket.
    Keys,
}

/// Why the service refuses to start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AccessError {
    /// `auto` on a non-loopback address with no key to authenticate anybody.
    #[error(
        "listening on {0} with no API keys: create one (`microswim keys create --tenant NAME --role admin`) \
         or give a bootstrap key (MICROSWIM_BOOTSTRAP_KEY or bootstrap_key_file), \
         or pass `--auth off` to run without authentication"
    )]
    NoKeys(SocketAddr),
}

impl Access {
    /// `mode` for a service on `listen` with `keys` usable keys.
    pub fn resolve(mode: AuthMode, listen: SocketAddr, keys: usize) -> Result<Access, AccessError> {
        match mode {
            AuthMode::Off => Ok(Access::Open),
            AuthMode::Required => Ok(Access::Keys),
            AuthMode::Auto if keys > 0 => Ok(Access::Keys),
            AuthMode::Auto if listen.ip().is_loopback() => Ok(Access::Open),
            AuthMode::Auto => Err(AccessError::NoKeys(listen)),
        }
    }
}

/// Why a request is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// 401: no or bad credentials.
    Unauthenticated(AuthError),
    /// 403: authenticated, but the role may not do this.
    Forbidden(&'static str),
    /// 429: this address failed to authenticate too often.
    TooManyFailures(RetryAfter),
    /// 429: the tenant is over its request rate.
    RateLimited(RetryAfter),
}

/// Rates the gate enforces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateLimits {
    /// REST requests per tenant and second (bursts of twice that).
    pub tenant_requests_per_sec: f64,
    /// Failed authentications per client address and minute.
    pub auth_failures_per_min: f64,
}

/// What a request asks for, as the middleware read it.
#[derive(Debug, Clone, Copy)]
pub struct Attempt<'a> {
    /// Any method but GET and HEAD, or a WebSocket upgrade.
    pub writes: bool,
    /// The URI path.
    pub path: &'a str,
    /// The `Authorization` header, if any.
    pub authorization: Option<&'a str>,
    /// The `ticket` query parameter of a stream upgrade, if any.
    pub ticket: Option<&'a str>,
    /// The peer's address (`None` when unknown: in-process tests).
    pub client: Option<IpAddr>,
}

/// The access policy and its state: keys, tickets, rate buckets.
#[derive(Debug)]
pub struct Gate {
    access: Access,
    keys: RwLock<KeySet>,
    /// Bumped by [`Gate::put_key`]: a reload read before it is stale.
    epoch: std::sync::atomic::AtomicU64,
    /// Accepted besides the store's keys (never stored, never listed).
    bootstrap: Option<KeyRecord>,
    tickets: TicketBook,
    tenant_rate: RateLimiter<TenantId>,
    failures: RateLimiter<Option<IpAddr>>,
}

impl Gate {
    /// A gate enforcing `access` with `keys` (the store's) and `bootstrap`.
    pub fn new(
        access: Access,
        keys: KeySet,
        bootstrap: Option<KeyRecord>,
        limits: GateLimits,
    ) -> Self {
        let rate = limits.tenant_requests_per_sec;
        let per_min = limits.auth_failures_per_min;
        Gate {
            access,
            keys: RwLock::new(keys),
            epoch: std::sync::atomic::AtomicU64::new(0),
            bootstrap,
            tickets: TicketBook::default(),
            tenant_rate: RateLimiter::new(rate, 2.0 * rate, 100_000),
            failures: RateLimiter::new(per_min / 60.0, per_min, 100_000),
        }
    }

    /// What the gate enforces.
    pub fn access(&self) -> Access {
        self.access
    }

    /// The epoch to pass to [`Gate::set_keys`] for a reload that starts now.
    pub fn epoch(&self) -> u64 {
        self.epoch.load(std::sync::atomic::Ordering::Acquire)
    }

    /// Replaces the store's keys with a reload read from epoch `read_at` on; a reload that
    /// raced a [`Gate::put_key`] is dropped (the next one sees the key). Keys created or
    /// revoked by another process take effect at the next reload.
    pub fn set_keys(&self, keys: KeySet, read_at: u64) -> bool {
        let mut set = self.keys.write().unwrap_or_else(PoisonError::into_inner);
        if self.epoch() != read_at {
            return false;
        }
        *set = keys;
        true
    }

    /// Adds or replaces one key (created or revoked through the API: effective at once).
    pub fn put_key(&self, record: KeyRecord) {
        let mut set = self.keys.write().unwrap_or_else(PoisonError::into_inner);
        set.insert(record);
        self.epoch.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
    }

    /// The tickets of stream upgrades.
    pub fn tickets(&self) -> &TicketBook {
        &self.tickets
    }

    /// Decides `attempt` at `now`.
    pub fn check(&self, a: &Attempt<'_>, now: Instant) -> Result<Principal, Refusal> {
        let principal = match self.access {
            Access::Open => Principal::open(),
            Access::Keys => {
                if let Some(wait) = self.failures.is_exhausted(&a.client, now) {
                    return Err(Refusal::TooManyFailures(wait));
                }
                match self.identify(a, now) {
                    Ok(p) => p,
                    Err(e) => {
                        // Counts the failure; the refusal is 401 even on the one that empties
                        // the bucket (the next one is 429).
                        let _ = self.failures.take(&a.client, now);
                        return Err(Refusal::Unauthenticated(e));
                    }
                }
            }
        };
        authorize(&principal, a)?;
        self.tenant_rate
            .take(&principal.tenant, now)
            .map_err(Refusal::RateLimited)?;
        Ok(principal)
    }

    fn identify(&self, a: &Attempt<'_>, now: Instant) -> Result<Principal, AuthError> {
        if let Some(header) = a.authorization {
            let token = super::bearer(header).ok_or(AuthError::Invalid)?;
            if let Some(b) = &self.bootstrap
                && let Ok(t) = super::ApiToken::parse(token)
                && t.id() == &b.id
            {
                return b.verify(&t);
            }
            return self
                .keys
                .read()
                .unwrap_or_else(PoisonError::into_inner)
                .authenticate(token);
        }
        if let (Some(ticket), Some(session)) = (a.ticket, stream_session(a.path)) {
            return self
                .tickets
                .redeem(ticket, session, now)
                .ok_or(AuthError::Invalid);
        }
        Err(AuthError::Missing)
    }
}

/// The role rules: key management and `/metrics` are an admin's; a viewer only reads (a
/// stream upgrade sends frames: it writes).
fn authorize(p: &Principal, a: &Attempt<'_>) -> Result<(), Refusal> {
    let admin_only =
        a.path == "/metrics" || a.path == "/v1/keys" || a.path.starts_with("/v1/keys/");
    if admin_only && p.role != Role::Admin {
        return Err(Refusal::Forbidden("this needs an admin key"));
    }
    if a.writes && !p.role.can_write() {
        return Err(Refusal::Forbidden("a viewer key only reads"));
    }
    Ok(())
}

/// `/v1/sessions/{id}/stream` or `…/watch` → `id` (the upgrades a ticket may open).
pub fn stream_session(path: &str) -> Option<&str> {
    let rest = path.strip_prefix("/v1/sessions/")?;
    rest.strip_suffix("/stream")
        .or_else(|| rest.strip_suffix("/watch"))
        .filter(|id| !id.is_empty() && !id.contains('/'))
}

/// True when the request changes state: any method but GET and HEAD, and the stream upgrade
/// (it sends frames). Watching (`…/watch`) and getting a ticket (`…/stream-ticket`: the
/// ticket carries the caller's role, and a viewer's cannot open the stream) only read.
pub fn writes(method_is_read: bool, upgrade: bool, path: &str) -> bool {
    if path.ends_with("/watch") || path.ends_with("/stream-ticket") {
        return false;
    }
    !method_is_read || upgrade
}

#[cfg(test)]
mod tests {
    use std::net::Ipv4Addr;

    use super::*;
    use crate::auth::ApiToken;

    fn gate(records: Vec<KeyRecord>, bootstrap: Option<KeyRecord>) -> Gate {
        Gate::new(
            Access::Keys,
            KeySet::new(records),
            bootstrap,
            GateLimits {
                tenant_requests_per_sec: 1.0,
                auth_failures_per_min: 3.0,
            },
        )
    }

    fn attempt<'a>(auth: Option<&'a str>, writes: bool, path: &'a str) -> Attempt<'a> {
        Attempt {
            writes,
            path,
            authorization: auth,
            ticket: None,
            client: Some(IpAddr::V4(Ipv4Addr::new(10, 0, 0, 1))),
        }
    }

    #[test]
    fn resolve_modes() {
        let lo: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:8080".parse().unwrap();
        assert_eq!(Access::resolve(AuthMode::Auto, lo, 0), Ok(Access::Open));
        assert_eq!(Access::resolve(AuthMode::Auto, lo, 1), Ok(Access::Keys));
        assert_eq!(Access::resolve(AuthMode::Auto, any, 1), Ok(Access::Keys));
        assert_eq!(
            Access::resolve(AuthMode::Auto, any, 0),
            Err(AccessError::NoKeys(any))
        );
        assert_eq!(Access::resolve(AuthMode::Off, any, 0), Ok(Access::Open));
        assert_eq!(Access::resolve(AuthMode::Required, lo, 0), Ok(Access::Keys));
    }

    #[test]
    fn roles_rates_and_failures() {
        let (op, viewer, boot) = (
            ApiToken::generate().unwrap(),
            ApiToken::generate().unwrap(),
            ApiToken::generate().unwrap(),
        );
        let rec = |t: &ApiToken, tenant: &str, role| {
            KeyRecord::new(t, tenant.parse().unwrap(), role, String::new(), 0)
        };
        let g = gate(
            vec![
                rec(&op, "a", Role::Operator),
                rec(&viewer, "b", Role::Viewer),
            ],
            Some(rec(&boot, "default", Role::Admin)),
        );
        let now = Instant::now();
        let bearer = |t: &ApiToken| format!("Bearer {}", t.reveal());
        let (op_h, viewer_h, boot_h) = (bearer(&op), bearer(&viewer), bearer(&boot));
        let p = g
            .check(&attempt(Some(&op_h), true, "/v1/sessions"), now)
            .unwrap();
        assert_eq!(p.tenant.as_str(), "a");
        // Rate: 1/s with a burst of 2.
        assert!(
            g.check(&attempt(Some(&op_h), false, "/v1/sessions"), now)
                .is_ok()
        );
        assert!(matches!(
            g.check(&attempt(Some(&op_h), false, "/v1/sessions"), now),
            Err(Refusal::RateLimited(RetryAfter(1)))
        ));
        assert_eq!(
            g.check(&attempt(Some(&viewer_h), true, "/v1/sessions"), now),
            Err(Refusal::Forbidden("a viewer key only reads"))
        );
        assert!(
            g.check(&attempt(Some(&viewer_h), false, "/v1/sessions"), now)
                .is_ok()
        );
        assert!(matches!(
            g.check(&attempt(Some(&viewer_h), false, "/v1/keys"), now),
            Err(Refusal::Forbidden(_))
        ));
        assert_eq!(
            g.check(&attempt(Some(&boot_h), false, "/metrics"), now)
                .unwrap()
                .role,
            Role::Admin
        );
        // Failures: 3 per minute per address, then 429 even for a good key.
        for _ in 0..3 {
            assert_eq!(
                g.check(&attempt(Some("Bearer nope"), false, "/v1/sessions"), now),
                Err(Refusal::Unauthenticated(AuthError::Invalid))
            );
        }
        assert!(matches!(
            g.check(&attempt(None, false, "/v1/sessions"), now),
            Err(Refusal::TooManyFailures(RetryAfter(20)))
        ));
        assert!(matches!(
            g.check(&attempt(Some(&boot_h), false, "/v1/jobs"), now),
            Err(Refusal::TooManyFailures(_))
        ));
        // Another address is not affected.
        let mut other = attempt(None, false, "/v1/sessions");
        other.client = None;
        assert_eq!(
            g.check(&other, now),
            Err(Refusal::Unauthenticated(AuthError::Missing))
        );
    }

    #[test]
    fn tickets_open_one_stream() {
        let g = gate(vec![], None);
        let now = Instant::now();
        let p = Principal {
            tenant: "lab".parse().unwrap(),
            role: Role::Operator,
            key: None,
        };
        let t = g.tickets().issue(&p, "abc", now).unwrap();
        let mut a = attempt(None, true, "/v1/sessions/abc/stream");
        a.ticket = Some(&t.ticket);
        assert_eq!(g.check(&a, now), Ok(p));
        assert!(g.check(&a, now).is_err(), "single use");
        assert_eq!(stream_session("/v1/sessions/abc/stream"), Some("abc"));
        assert_eq!(stream_session("/v1/sessions//stream"), None);
        assert_eq!(stream_session("/v1/sessions/a/b/stream"), None);
    }
}

//! Short-lived, single-use tickets for opening a session's WebSocket from a browser (which
//! cannot set an `Authorization` header on an upgrade): issued to an authenticated principal
//! for one session, redeemed once as `?ticket=` within [`TicketBook::TTL`].

use std::collections::HashMap;
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

use super::Principal;

/// A ticket as issued.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamTicket {
    /// 128 random bits, hex.
    pub ticket: String,
    /// Seconds it stays valid.
    pub expires_in_secs: u64,
}

#[derive(Debug)]
struct Entry {
    principal: Principal,
    session: String,
    expires: Instant,
}

/// Outstanding tickets (bounded: at most [`TicketBook::MAX`]).
#[derive(Debug, Default)]
pub struct TicketBook {
    map: Mutex<HashMap<String, Entry>>,
}

impl TicketBook {
    /// Validity of a ticket.
    pub const TTL: Duration = Duration::from_secs(30);
    /// Outstanding tickets at most; issuing beyond it drops the expired ones, then refuses.
    pub const MAX: usize = 10_000;

    /// A ticket for `principal` to open `session`'s stream, or `None` when too many are
    /// outstanding (or the random source failed).
    pub fn issue(
        &self,
        principal: &Principal,
        session: &str,
        now: Instant,
    ) -> Option<StreamTicket> {
        let ticket = super::random_hex(16).ok()?;
        let mut map = self.map.lock().unwrap_or_else(PoisonError::into_inner);
        if map.len() >= Self::MAX {
            map.retain(|_, e| e.expires > now);
            if map.len() >= Self::MAX {
                return None;
            }
        }
        map.insert(
            ticket.clone(),
            Entry {
                principal: principal.clone(),
                session: session.to_string(),
                expires: now + Self::TTL,
            },
        );
        Some(StreamTicket {
            ticket,
            expires_in_secs: Self::TTL.as_secs(),
        })
    }

    /// The principal of `ticket` if it was issued for `session` and has not expired; the
    /// ticket is spent either way.
    pub fn redeem(&self, ticket: &str, session: &str, now: Instant) -> Option<Principal> {
        let entry = self
            .map
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .remove(ticket)?;
        (entry.session == session && entry.expires > now).then_some(entry.principal)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn single_use_bound_to_session_and_time() {
        let book = TicketBook::default();
        let p = Principal::open();
        let t0 = Instant::now();
        let t = book.issue(&p, "s1", t0).unwrap();
        assert_eq!(t.ticket.len(), 32);
        assert_eq!(book.redeem(&t.ticket, "s1", t0), Some(p.clone()));
        assert_eq!(book.redeem(&t.ticket, "s1", t0), None, "spent");
        let t = book.issue(&p, "s1", t0).unwrap();
        assert_eq!(book.redeem(&t.ticket, "s2", t0), None, "other session");
        assert_eq!(
            book.redeem(&t.ticket, "s1", t0),
            None,
            "spent by the wrong try"
        );
        let t = book.issue(&p, "s1", t0).unwrap();
        assert_eq!(
            book.redeem(&t.ticket, "s1", t0 + TicketBook::TTL),
            None,
            "expired"
        );
    }
}

//! Retention of closed recordings: which to delete so that the store keeps at most a given
//! age and size of them. Live sessions' recordings are never deleted; the policy only picks
//! closed ones, oldest closing first.
//!
//! A recording's size is what its rows hold: the frames' records, the events' payloads and
//! the configuration (SQLite's page and index overhead comes on top, and a deleted
//! recording's pages are reused by later writes rather than returned to the file system).

/// What the store may keep of closed recordings. Both limits unset: everything, forever.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RetentionPolicy {
    /// A recording closed longer ago than this is deleted, ms.
    pub max_age_ms: Option<i64>,
    /// While all recordings together (live ones included) hold more than this, the oldest
    /// closed ones are deleted, bytes.
    pub max_bytes: Option<u64>,
}

/// One recording's size and state.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingSize {
    /// Session id.
    pub id: String,
    /// When it was closed, ms since the Unix epoch; `None` while the session is live.
    pub closed_at_ms: Option<i64>,
    /// Bytes its rows hold.
    pub bytes: u64,
}

/// Why a recording is deleted (label of `microswim_recordings_purged_total`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PurgeReason {
    /// Closed longer ago than `max_age_ms`.
    Age,
    /// Deleted to bring the total under `max_bytes`.
    Bytes,
}

impl PurgeReason {
    /// Metric label.
    pub fn as_str(self) -> &'static str {
        match self {
            PurgeReason::Age => "age",
            PurgeReason::Bytes => "bytes",
        }
    }
}

/// What a policy deletes from a store.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PurgePlan {
    /// Recordings to delete with the reason, oldest closing first.
    pub delete: Vec<(RecordingSize, PurgeReason)>,
    /// Bytes of all recordings before.
    pub bytes_before: u64,
    /// Bytes of all recordings once the plan is carried out.
    pub bytes_after: u64,
}

/// The recordings `policy` deletes at `now_ms`: every closed one older than the age limit,
/// then closed ones, oldest closing first, while the total exceeds the size limit. The total
/// may stay above `max_bytes` when live recordings alone exceed it.
pub fn plan(recordings: &[RecordingSize], policy: &RetentionPolicy, now_ms: i64) -> PurgePlan {
    let bytes_before: u64 = recordings.iter().map(|r| r.bytes).sum();
    let mut closed: Vec<&RecordingSize> = recordings
        .iter()
        .filter(|r| r.closed_at_ms.is_some())
        .collect();
    // Oldest closing first; the id breaks ties, so the plan does not depend on input order.
    closed.sort_by(|a, b| (a.closed_at_ms, &a.id).cmp(&(b.closed_at_ms, &b.id)));
    let mut total = bytes_before;
    let mut delete = Vec::new();
    for r in closed {
        let closed_at = r.closed_at_ms.unwrap_or(i64::MAX);
        let reason = match (policy.max_age_ms, policy.max_bytes) {
            (Some(age), _) if now_ms.saturating_sub(closed_at) > age => PurgeReason::Age,
            (_, Some(max)) if total > max => PurgeReason::Bytes,
            _ => continue,
        };
        total -= r.bytes;
        delete.push((r.clone(), reason));
    }
    PurgePlan {
        delete,
        bytes_before,
        bytes_after: total,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(id: &str, closed_at_ms: Option<i64>, bytes: u64) -> RecordingSize {
        RecordingSize {
            id: id.into(),
            closed_at_ms,
            bytes,
        }
    }

    fn ids(p: &PurgePlan) -> Vec<(&str, PurgeReason)> {
        p.delete
            .iter()
            .map(|(r, why)| (r.id.as_str(), *why))
            .collect()
    }

    #[test]
    fn age_deletes_only_closed_recordings_older_than_the_limit() {
        let rs = [
            rec("live", None, 10),
            rec("old", Some(1_000), 20),
            rec("new", Some(9_500), 30),
        ];
        let policy = RetentionPolicy {
            max_age_ms: Some(1_000),
            max_bytes: None,
        };
        let p = plan(&rs, &policy, 10_000);
        assert_eq!(ids(&p), [("old", PurgeReason::Age)]);
        assert_eq!((p.bytes_before, p.bytes_after), (60, 40));
        // Exactly at the limit is kept.
        assert!(plan(&rs, &policy, 2_000).delete.is_empty());
    }

    #[test]
    fn size_deletes_the_oldest_closed_until_under_the_limit_never_a_live_one() {
        let rs = [
            rec("c", Some(300), 40),
            rec("live", None, 50),
            rec("a", Some(100), 40),
            rec("b", Some(200), 40),
        ];
        let policy = RetentionPolicy {
            max_age_ms: None,
            max_bytes: Some(100),
        };
        let p = plan(&rs, &policy, 1_000);
        assert_eq!(
            ids(&p),
            [("a", PurgeReason::Bytes), ("b", PurgeReason::Bytes)]
        );
        assert_eq!((p.bytes_before, p.bytes_after), (170, 90));
        // Live recordings alone above the limit: every closed one goes, the live one stays.
        let tight = RetentionPolicy {
            max_bytes: Some(10),
            ..policy
        };
        let p = plan(&rs, &tight, 1_000);
        assert_eq!(p.delete.len(), 3);
        assert_eq!(p.bytes_after, 50);
    }

    #[test]
    fn both_limits_and_no_limit() {
        let rs = [
            rec("a", Some(100), 40),
            rec("b", Some(900), 40),
            rec("c", Some(950), 40),
        ];
        let both = RetentionPolicy {
            max_age_ms: Some(500),
            max_bytes: Some(50),
        };
        let p = plan(&rs, &both, 1_000);
        assert_eq!(
            ids(&p),
            [("a", PurgeReason::Age), ("b", PurgeReason::Bytes)]
        );
        let none = RetentionPolicy::default();
        assert!(plan(&rs, &none, i64::MAX).delete.is_empty());
    }
}

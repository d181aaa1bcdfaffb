//! Identifiers as types: a session id, a job id and a frame's place in its session are not
//! interchangeable strings and integers.
//!
//! Ids are UUID v4, written lower-case hyphenated (the store's keys and the URLs); any form
//! `uuid` reads is accepted on input and written back canonical.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use uuid::Uuid;

/// Length of a hyphenated UUID.
const UUID_TEXT: usize = 36;

macro_rules! uuid_id {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        ///
        /// Holds its canonical text as well as the UUID, so [`Self::as_str`] allocates nothing
        /// (the store is keyed by the text).
        #[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name {
            uuid: Uuid,
            // Invariant: the lower-case hyphenated form of `uuid` (ASCII).
            text: [u8; UUID_TEXT],
        }

        impl $name {
            /// A new random (v4) id.
            pub fn random() -> Self {
                Uuid::new_v4().into()
            }

            /// The UUID.
            pub fn uuid(&self) -> Uuid {
                self.uuid
            }

            /// Lower-case hyphenated text.
            pub fn as_str(&self) -> &str {
                // `text` is ASCII by construction.
                std::str::from_utf8(&self.text).unwrap_or_default()
            }
        }

        impl From<Uuid> for $name {
            fn from(uuid: Uuid) -> Self {
                let mut text = [0u8; UUID_TEXT];
                uuid.hyphenated().encode_lower(&mut text);
                $name { uuid, text }
            }
        }

        impl FromStr for $name {
            type Err = uuid::Error;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Uuid::parse_str(s).map(Into::into)
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}({})", stringify!($name), self.as_str())
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(self.as_str())
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                Uuid::deserialize(d).map(Into::into)
            }
        }
    };
}

uuid_id!(
    /// A swimmer session's id (also its recording's).
    SessionId
);

uuid_id!(
    /// A background job's id.
    JobId
);

/// A frame's position in its session's arrival order: 0 for the first accepted frame,
/// contiguous. An event recorded "at" `Seq(n)` happened after `n` frames.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, Serialize, Deserialize,
)]
#[serde(transparent)]
pub struct Seq(pub u64);

impl Seq {
    /// The first frame.
    pub const FIRST: Seq = Seq(0);
    /// After every frame (an upper bound for "events up to").
    pub const END: Seq = Seq(u64::MAX);

    /// The next frame's.
    #[must_use]
    pub fn next(self) -> Seq {
        Seq(self.0 + 1)
    }

    /// `n` frames later.
    #[must_use]
    pub fn after(self, n: u64) -> Seq {
        Seq(self.0 + n)
    }

    /// The number.
    pub fn get(self) -> u64 {
        self.0
    }
}

impl From<u64> for Seq {
    fn from(n: u64) -> Self {
        Seq(n)
    }
}

impl fmt::Display for Seq {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_are_canonical_text_whatever_form_was_read() {
        let upper = "67E55044-10B1-426F-9247-BB680E5FE0C8";
        let id: SessionId = upper.parse().unwrap();
        assert_eq!(id.as_str(), "67e55044-10b1-426f-9247-bb680e5fe0c8");
        assert_eq!(id.to_string(), id.as_str());
        let simple: SessionId = "67e5504410b1426f9247bb680e5fe0c8".parse().unwrap();
        assert_eq!(simple, id);
        let json = serde_json::to_string(&id).unwrap();
        assert_eq!(json, "\"67e55044-10b1-426f-9247-bb680e5fe0c8\"");
        assert_eq!(serde_json::from_str::<SessionId>(&json).unwrap(), id);
        assert!("not-a-uuid".parse::<SessionId>().is_err());
        assert!(serde_json::from_str::<JobId>("\"x\"").is_err());
    }

    #[test]
    fn random_ids_differ_and_round_trip() {
        let (a, b) = (SessionId::random(), SessionId::random());
        assert_ne!(a, b);
        assert_eq!(a.as_str().parse::<SessionId>().unwrap(), a);
        assert_eq!(a.uuid().to_string(), a.as_str());
    }

    #[test]
    fn seq_orders_and_counts() {
        assert!(Seq::FIRST < Seq::FIRST.next());
        assert_eq!(Seq(3).after(2), Seq(5));
        assert_eq!(serde_json::to_string(&Seq(7)).unwrap(), "7");
        assert!(Seq(u64::MAX - 1) < Seq::END);
    }
}

/// The name of one running replica of the service: the owner recorded in a session's lease
/// (PostgreSQL store). Unique among live processes: the default is `hostname:port`, which two
/// processes cannot share (the pod name in Kubernetes). At most 200 printable ASCII
/// characters, no spaces.
#[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ReplicaId(String);

/// A replica id that breaks the rules of [`ReplicaId`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("a replica id is 1 to 200 printable ASCII characters without spaces, not `{0}`")]
pub struct BadReplicaId(pub String);

impl ReplicaId {
    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `host:port` for a process listening on `port` (the host name from `HOSTNAME`, else
    /// `/etc/hostname`, else `localhost`).
    pub fn default_for_port(port: u16) -> ReplicaId {
        let host = std::env::var("HOSTNAME")
            .ok()
            .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
            .map(|h| h.trim().to_string())
            .filter(|h| !h.is_empty() && h.parse::<ReplicaId>().is_ok())
            .unwrap_or_else(|| "localhost".to_string());
        ReplicaId(format!("{host}:{port}"))
    }
}

impl FromStr for ReplicaId {
    type Err = BadReplicaId;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.is_empty() || s.len() > 200 || !s.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(BadReplicaId(s.to_string()));
        }
        Ok(ReplicaId(s.to_string()))
    }
}

impl fmt::Display for ReplicaId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl fmt::Debug for ReplicaId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ReplicaId({})", self.0)
    }
}

//! Who is asking: API keys, tenants, roles, WebSocket tickets and rate limits (no I/O; the
//! store keeps the key records, the API layer reads the `Authorization` header).
//!
//! ## Invariants
//! * A token is `msk_<id>_<secret>`: `id` 16 lowercase hex digits (public, names the key in
//!   lists and logs), `secret` 64 lowercase hex digits (256 random bits). Only SHA-256 of the
//!   secret is kept; it is compared in constant time. The secret is never logged, stored or
//!   returned again after [`ApiToken::generate`].
//! * Every session, recording and job belongs to one [`TenantId`]. A [`Principal`] sees its
//!   own tenant's resources; only [`Role::Admin`] sees every tenant's. Another tenant's id is
//!   answered like an unknown one (no existence oracle).
//! * Every authentication failure is the same [`AuthError`] to the client (nothing says
//!   whether the id exists or the key was revoked).

mod gate;
mod limit;
mod ticket;

use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

pub use gate::{Access, AccessError, Attempt, AuthMode, Gate, GateLimits, Refusal, writes};
pub use limit::{RateLimiter, RetryAfter};
pub use ticket::{StreamTicket, TicketBook};

/// Prefix of every API token.
pub const TOKEN_PREFIX: &str = "msk_";
/// Hex digits of a key id (64 bits).
pub const KEY_ID_HEX: usize = 16;
/// Hex digits of a key secret (256 bits).
pub const SECRET_HEX: usize = 64;

/// A malformed tenant name, role or token.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// Tenant names are 1–63 characters of `a-z 0-9 _ -`, starting with a letter or digit.
    #[error(
        "tenant `{0}`: use 1-63 characters of a-z, 0-9, `_` and `-`, starting with a letter or digit"
    )]
    Tenant(String),
    /// Not one of `admin`, `operator`, `viewer`.
    #[error("role `{0}`: use admin, operator or viewer")]
    Role(String),
    /// Not `msk_<16 hex>_<64 hex>`.
    #[error("not an API token (expected msk_<16 hex digits>_<64 hex digits>)")]
    Token,
    /// Not 16 lowercase hex digits.
    #[error("key id `{0}`: expected 16 lowercase hex digits")]
    KeyId(String),
}

/// The owner of sessions, recordings and jobs (a lab group).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct TenantId(String);

impl TenantId {
    /// The tenant of everything created while authentication is off.
    pub fn default_tenant() -> Self {
        TenantId("default".to_string())
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Default for TenantId {
    fn default() -> Self {
        TenantId::default_tenant()
    }
}

impl FromStr for TenantId {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        let ok = (1..=63).contains(&s.len())
            && s.bytes()
                .next()
                .is_some_and(|b| b.is_ascii_lowercase() || b.is_ascii_digit())
            && s.bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-');
        if ok {
            Ok(TenantId(s.to_string()))
        } else {
            Err(ParseError::Tenant(s.chars().take(80).collect()))
        }
    }
}

impl TryFrom<String> for TenantId {
    type Error = ParseError;
    fn try_from(s: String) -> Result<Self, ParseError> {
        s.parse()
    }
}

impl From<TenantId> for String {
    fn from(t: TenantId) -> String {
        t.0
    }
}

impl fmt::Display for TenantId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// What a key may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Everything, in every tenant, including key management.
    Admin,
    /// Read and write its own tenant's sessions, recordings and jobs.
    Operator,
    /// Read its own tenant's sessions, recordings and jobs.
    Viewer,
}

impl Role {
    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Admin => "admin",
            Role::Operator => "operator",
            Role::Viewer => "viewer",
        }
    }

    /// True when the role may change state (create, post, delete, submit).
    pub fn can_write(self) -> bool {
        matches!(self, Role::Admin | Role::Operator)
    }
}

impl FromStr for Role {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        match s {
            "admin" => Ok(Role::Admin),
            "operator" => Ok(Role::Operator),
            "viewer" => Ok(Role::Viewer),
            _ => Err(ParseError::Role(s.chars().take(40).collect())),
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The public name of a key: 16 lowercase hex digits.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct KeyId(String);

impl KeyId {
    /// The id.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl FromStr for KeyId {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, ParseError> {
        if is_lower_hex(s, KEY_ID_HEX) {
            Ok(KeyId(s.to_string()))
        } else {
            Err(ParseError::KeyId(s.chars().take(40).collect()))
        }
    }
}

impl TryFrom<String> for KeyId {
    type Error = ParseError;
    fn try_from(s: String) -> Result<Self, ParseError> {
        s.parse()
    }
}

impl From<KeyId> for String {
    fn from(k: KeyId) -> String {
        k.0
    }
}

impl fmt::Display for KeyId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// SHA-256 of a key's secret: all the store keeps of it.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct SecretHash(pub [u8; 32]);

impl SecretHash {
    /// The hash of `secret` (its hex text).
    pub fn of(secret: &str) -> Self {
        SecretHash(Sha256::digest(secret.as_bytes()).into())
    }

    /// Constant-time comparison.
    pub fn matches(&self, other: &SecretHash) -> bool {
        self.0.ct_eq(&other.0).into()
    }
}

impl fmt::Debug for SecretHash {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SecretHash(..)")
    }
}

/// A whole token, as the client holds it. Its `Debug` hides the secret.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiToken {
    id: KeyId,
    secret: String,
}

impl ApiToken {
    /// A fresh token from the operating system's random source.
    pub fn generate() -> Result<Self, getrandom::Error> {
        let mut bytes = [0u8; KEY_ID_HEX / 2 + SECRET_HEX / 2];
        getrandom::fill(&mut bytes)?;
        let (id, secret) = bytes.split_at(KEY_ID_HEX / 2);
        Ok(ApiToken {
            id: KeyId(hex(id)),
            secret: hex(secret),
        })
    }

    /// Parses `msk_<id>_<secret>` (surrounding whitespace ignored: secret files end in a
    /// newline).
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        let rest = text
            .trim()
            .strip_prefix(TOKEN_PREFIX)
            .ok_or(ParseError::Token)?;
        let (id, secret) = rest.split_once('_').ok_or(ParseError::Token)?;
        if !is_lower_hex(id, KEY_ID_HEX) || !is_lower_hex(secret, SECRET_HEX) {
            return Err(ParseError::Token);
        }
        Ok(ApiToken {
            id: KeyId(id.to_string()),
            secret: secret.to_string(),
        })
    }

    /// The key's public id.
    pub fn id(&self) -> &KeyId {
        &self.id
    }

    /// The hash the store keeps.
    pub fn hash(&self) -> SecretHash {
        SecretHash::of(&self.secret)
    }

    /// The whole token text (shown once, when the key is created).
    pub fn reveal(&self) -> String {
        format!("{TOKEN_PREFIX}{}_{}", self.id, self.secret)
    }
}

impl fmt::Debug for ApiToken {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ApiToken({TOKEN_PREFIX}{}_…)", self.id)
    }
}

/// A key as the store keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyRecord {
    /// Public id.
    pub id: KeyId,
    /// Owner.
    pub tenant: TenantId,
    /// Powers.
    pub role: Role,
    /// SHA-256 of the secret.
    pub hash: SecretHash,
    /// Free text (who holds it).
    pub label: String,
    /// Creation time, Unix ms.
    pub created_at_ms: i64,
    /// Revocation time, Unix ms; a revoked key authenticates nothing.
    pub revoked_at_ms: Option<i64>,
}

impl KeyRecord {
    /// A record for `token`.
    pub fn new(token: &ApiToken, tenant: TenantId, role: Role, label: String, now_ms: i64) -> Self {
        KeyRecord {
            id: token.id().clone(),
            tenant,
            role,
            hash: token.hash(),
            label,
            created_at_ms: now_ms,
            revoked_at_ms: None,
        }
    }
}

/// Who a request acts for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    /// Its tenant (resources it creates belong there).
    pub tenant: TenantId,
    /// Its powers.
    pub role: Role,
    /// The key it authenticated with (`None` while authentication is off).
    pub key: Option<KeyId>,
}

impl Principal {
    /// The principal of every request while authentication is off: an admin of the default
    /// tenant.
    pub fn open() -> Self {
        Principal {
            tenant: TenantId::default_tenant(),
            role: Role::Admin,
            key: None,
        }
    }

    /// True when the principal may see resources of `tenant`.
    pub fn sees(&self, tenant: &TenantId) -> bool {
        self.role == Role::Admin || &self.tenant == tenant
    }
}

/// Why a request is not authenticated (all alike to the client).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// No `Authorization: Bearer` header (or ticket).
    #[error("missing credentials: send `Authorization: Bearer <API key>`")]
    Missing,
    /// A token that is malformed, unknown, revoked or wrong.
    #[error("invalid credentials: the API key is not valid")]
    Invalid,
}

/// The keys the service accepts, by id.
#[derive(Debug, Default, Clone)]
pub struct KeySet {
    by_id: HashMap<KeyId, KeyRecord>,
}

impl KeySet {
    /// A set of `records` (revoked ones are kept, so that they are known to be revoked).
    pub fn new(records: impl IntoIterator<Item = KeyRecord>) -> Self {
        KeySet {
            by_id: records.into_iter().map(|r| (r.id.clone(), r)).collect(),
        }
    }

    /// Adds or replaces one record.
    pub fn insert(&mut self, record: KeyRecord) {
        self.by_id.insert(record.id.clone(), record);
    }

    /// Number of keys that are not revoked.
    pub fn active(&self) -> usize {
        self.by_id
            .values()
            .filter(|r| r.revoked_at_ms.is_none())
            .count()
    }

    /// The principal of the bearer token `text`.
    pub fn authenticate(&self, text: &str) -> Result<Principal, AuthError> {
        let token = ApiToken::parse(text).map_err(|_| AuthError::Invalid)?;
        self.by_id
            .get(token.id())
            .ok_or(AuthError::Invalid)?
            .verify(&token)
    }
}

impl KeyRecord {
    /// The principal of `token` if it is this key's and the key is not revoked.
    pub fn verify(&self, token: &ApiToken) -> Result<Principal, AuthError> {
        // Hash and compare before looking at the revocation, so that the time taken does not
        // tell a revoked key from a wrong secret.
        let matches = self.id == token.id && self.hash.matches(&token.hash());
        if !matches || self.revoked_at_ms.is_some() {
            return Err(AuthError::Invalid);
        }
        Ok(Principal {
            tenant: self.tenant.clone(),
            role: self.role,
            key: Some(self.id.clone()),
        })
    }
}

/// `Bearer <token>` → the token text (scheme case-insensitive, RFC 6750 §2.1).
pub fn bearer(header: &str) -> Option<&str> {
    let (scheme, rest) = header.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
}

fn is_lower_hex(s: &str, len: usize) -> bool {
    s.len() == len && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push(DIGITS[usize::from(b >> 4)] as char);
        s.push(DIGITS[usize::from(b & 15)] as char);
    }
    s
}

/// Random hex text of `bytes` random bytes (tickets).
pub(crate) fn random_hex(bytes: usize) -> Result<String, getrandom::Error> {
    let mut buf = vec![0u8; bytes];
    getrandom::fill(&mut buf)?;
    Ok(hex(&buf))
}

#[cfg(test)]
mod tests;

//! The `api_keys` table: key records of [`crate::auth`] (id, tenant, role, SHA-256 of the
//! secret, label, creation and revocation times). Keys are few and change rarely: each call is
//! one statement on its own connection (file stores) or on the writer's (in memory), outside
//! the frame path.

use std::path::Path;

use rusqlite::{Connection, params};

use super::{PgStore, SqliteStore, Store, StoreError, schema};
use crate::auth::{KeyId, KeyRecord, Role, SecretHash, TenantId};

impl SqliteStore {
    /// Every key record, revoked ones included, by id.
    pub fn keys(&self) -> Result<Vec<KeyRecord>, StoreError> {
        self.with_keys(list)
    }

    /// Adds a key. Fails with [`StoreError::Invalid`] if its id exists.
    pub fn insert_key(&self, record: &KeyRecord) -> Result<(), StoreError> {
        let r = record.clone();
        self.with_keys(move |c| insert(c, &r))
    }

    /// Revokes a key at `at_ms` (a revoked key stays listed). `Ok(None)` when no key has that
    /// id; revoking twice keeps the first time.
    pub fn revoke_key(&self, id: &KeyId, at_ms: i64) -> Result<Option<KeyRecord>, StoreError> {
        let id = id.clone();
        self.with_keys(move |c| revoke(c, &id, at_ms))
    }

    fn with_keys<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, StoreError> {
        match &self.path {
            Some(path) => {
                let conn = schema::open_keys(path, self.busy_timeout_ms)?;
                f(&conn)
            }
            None => self.read(None, f),
        }
    }
}

/// The `api_keys` table of a store, opened alone: for the `microswim keys` command, which may
/// run while a service has the store open (a second SQLite store on the same file would also
/// open its frame log, which belongs to one process; PostgreSQL has no such limit). A missing
/// SQLite file is created with the schema first (no service can be using it).
pub enum KeyFile {
    /// The table in a SQLite file.
    Sqlite(Connection),
    /// The table in PostgreSQL.
    Postgres(PgStore),
}

impl KeyFile {
    /// Opens the keys of the SQLite store at `path`.
    pub fn open(path: &Path) -> Result<KeyFile, StoreError> {
        if !path.exists() {
            Store::open(path)?.close()?;
        }
        let conn = schema::open_keys(path, 5_000)?;
        let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if version != schema::SCHEMA_VERSION {
            return Err(StoreError::Invalid(format!(
                "{} has schema version {version}, this build {}; start the service once on it to migrate",
                path.display(),
                schema::SCHEMA_VERSION
            )));
        }
        Ok(KeyFile::Sqlite(conn))
    }

    /// Opens the keys of the PostgreSQL store at `url` (migrating it if needed).
    pub fn connect(url: &str) -> Result<KeyFile, StoreError> {
        let opts = super::StoreOptions {
            queue_capacity: 1,
            ..super::StoreOptions::default()
        };
        PgStore::connect(url, opts).map(KeyFile::Postgres)
    }

    /// Every key record, by id.
    pub fn keys(&self) -> Result<Vec<KeyRecord>, StoreError> {
        match self {
            KeyFile::Sqlite(c) => list(c),
            KeyFile::Postgres(s) => s.keys(),
        }
    }

    /// Adds a key.
    pub fn insert_key(&self, record: &KeyRecord) -> Result<(), StoreError> {
        match self {
            KeyFile::Sqlite(c) => insert(c, record),
            KeyFile::Postgres(s) => s.insert_key(record),
        }
    }

    /// Revokes a key (see [`Store::revoke_key`]).
    pub fn revoke_key(&self, id: &KeyId, at_ms: i64) -> Result<Option<KeyRecord>, StoreError> {
        match self {
            KeyFile::Sqlite(c) => revoke(c, id, at_ms),
            KeyFile::Postgres(s) => s.revoke_key(id, at_ms),
        }
    }
}

fn insert(c: &Connection, r: &KeyRecord) -> Result<(), StoreError> {
    let n = c.execute(
        "INSERT INTO api_keys (id, tenant, role, secret_sha256, label, created_at_ms, revoked_at_ms)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7) ON CONFLICT (id) DO NOTHING",
        params![
            r.id.as_str(),
            r.tenant.as_str(),
            r.role.as_str(),
            &r.hash.0[..],
            r.label,
            r.created_at_ms,
            r.revoked_at_ms
        ],
    )?;
    if n == 0 {
        return Err(StoreError::Invalid(format!("key {} exists", r.id)));
    }
    Ok(())
}

fn revoke(c: &Connection, id: &KeyId, at_ms: i64) -> Result<Option<KeyRecord>, StoreError> {
    c.execute(
        "UPDATE api_keys SET revoked_at_ms = ?2 WHERE id = ?1 AND revoked_at_ms IS NULL",
        params![id.as_str(), at_ms],
    )?;
    Ok(list(c)?.into_iter().find(|r| &r.id == id))
}

fn list(c: &Connection) -> Result<Vec<KeyRecord>, StoreError> {
    let mut st = c.prepare_cached(
        "SELECT id, tenant, role, secret_sha256, label, created_at_ms, revoked_at_ms
         FROM api_keys ORDER BY id",
    )?;
    let rows = st.query_map([], |r| {
        Ok((
            r.get::<_, String>(0)?,
            r.get::<_, String>(1)?,
            r.get::<_, String>(2)?,
            r.get::<_, Vec<u8>>(3)?,
            r.get::<_, String>(4)?,
            r.get::<_, i64>(5)?,
            r.get::<_, Option<i64>>(6)?,
        ))
    })?;
    let mut out = Vec::new();
    for row in rows {
        let (id, tenant, role, hash, label, created_at_ms, revoked_at_ms) = row?;
        let bad = |what: &str| StoreError::Invalid(format!("api_keys row `{id}`: bad {what}"));
        let hash: [u8; 32] = hash.as_slice().try_into().map_err(|_| bad("hash"))?;
        out.push(KeyRecord {
            id: id.parse().map_err(|_| bad("id"))?,
            tenant: tenant.parse::<TenantId>().map_err(|_| bad("tenant"))?,
            role: role.parse::<Role>().map_err(|_| bad("role"))?,
            hash: SecretHash(hash),
            label,
            created_at_ms,
            revoked_at_ms,
        });
    }
    Ok(out)
}

/// The key with `id`, if any (for tests of the table).
#[cfg(test)]
pub(super) fn get(c: &Connection, id: &str) -> Result<Option<String>, StoreError> {
    use rusqlite::OptionalExtension;
    Ok(
        c.query_row("SELECT tenant FROM api_keys WHERE id = ?1", [id], |r| {
            r.get(0)
        })
        .optional()?,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auth::{ApiToken, KeySet};

    fn check(store: &Store) {
        let token = ApiToken::generate().unwrap();
        let rec = KeyRecord::new(
            &token,
            "lab-a".parse().unwrap(),
            Role::Viewer,
            "bench".into(),
            5,
        );
        store.insert_key(&rec).unwrap();
        assert!(store.insert_key(&rec).is_err(), "ids are unique");
        let keys = store.keys().unwrap();
        assert_eq!(keys, vec![rec.clone()]);
        assert!(KeySet::new(keys).authenticate(&token.reveal()).is_ok());
        let revoked = store.revoke_key(token.id(), 9).unwrap().unwrap();
        assert_eq!(revoked.revoked_at_ms, Some(9));
        assert_eq!(
            store
                .revoke_key(token.id(), 11)
                .unwrap()
                .unwrap()
                .revoked_at_ms,
            Some(9)
        );
        assert!(
            KeySet::new(store.keys().unwrap())
                .authenticate(&token.reveal())
                .is_err()
        );
        let other = ApiToken::generate().unwrap();
        assert_eq!(store.revoke_key(other.id(), 1).unwrap(), None);
    }

    #[test]
    fn keys_in_memory() {
        check(&Store::in_memory().unwrap());
    }

    #[test]
    fn keys_in_a_file_survive_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("k.db");
        let store = Store::open(&path).unwrap();
        check(&store);
        store.close().unwrap();
        let store = Store::open(&path).unwrap();
        assert_eq!(store.keys().unwrap().len(), 1);
        let conn = Connection::open(&path).unwrap();
        let id = store.keys().unwrap()[0].id.to_string();
        assert_eq!(get(&conn, &id).unwrap().as_deref(), Some("lab-a"));
        // The command's view of the same file, while the store is open.
        let file = KeyFile::open(&path).unwrap();
        let token = ApiToken::generate().unwrap();
        let rec = KeyRecord::new(
            &token,
            "lab-b".parse().unwrap(),
            Role::Admin,
            String::new(),
            1,
        );
        file.insert_key(&rec).unwrap();
        assert_eq!(
            store.keys().unwrap().len(),
            2,
            "the open store sees the command's key"
        );
        assert!(file.revoke_key(token.id(), 2).unwrap().is_some());
        assert!(
            KeySet::new(store.keys().unwrap())
                .authenticate(&token.reveal())
                .is_err()
        );
    }
}

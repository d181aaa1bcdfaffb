//! `microswim keys`: API keys in the store's `api_keys` table. `create` prints the token once
//! (its last line of stdout is the token); a running service picks up created and revoked
//! keys within [`crate::app::KEY_RELOAD`].

use std::path::PathBuf;

use clap::{Args, Subcommand};

use crate::auth::{ApiToken, KeyId, KeyRecord, Role, TenantId};
use crate::store::{KeyFile, unix_ms_now};

/// `microswim keys …`.
#[derive(Debug, Args)]
pub struct KeysArgs {
    /// The store (SQLite file) holding the keys; the service's `db_path`.
    #[arg(
        long,
        env = "MICROSWIM_DB_PATH",
        default_value = "microswim.db",
        global = true
    )]
    pub db_path: PathBuf,
    /// A PostgreSQL store instead (`postgres://…`); the service's `db_url`.
    #[arg(long, env = "MICROSWIM_DB_URL", global = true)]
    pub db_url: Option<String>,
    #[command(subcommand)]
    command: KeysCommand,
}

#[derive(Debug, Subcommand)]
enum KeysCommand {
    /// Create a key; prints its id, then the token on the last line (shown only now).
    Create {
        /// Tenant the key acts for (1-63 characters of a-z, 0-9, `_`, `-`).
        #[arg(long)]
        tenant: String,
        /// admin (keys, every tenant), operator (read/write own tenant), viewer (read-only).
        #[arg(long)]
        role: String,
        /// Free text: who holds the key.
        #[arg(long, default_value = "")]
        label: String,
    },
    /// List keys (never their secrets).
    List,
    /// Revoke a key by id (the 16 hex digits after `msk_`).
    Revoke {
        /// Key id.
        id: String,
    },
    /// Print a fresh random token without storing it (for a bootstrap Secret).
    Token,
}

/// Runs the subcommand.
pub fn run(args: &KeysArgs) -> Result<(), String> {
    if let KeysCommand::Token = args.command {
        println!("{}", fresh()?.reveal());
        return Ok(());
    }
    let store = match args.db_url.as_deref().filter(|u| !u.is_empty()) {
        Some(url) => KeyFile::connect(url).map_err(|e| format!("--db-url: {e}"))?,
        None => {
            KeyFile::open(&args.db_path).map_err(|e| format!("{}: {e}", args.db_path.display()))?
        }
    };
    match &args.command {
        KeysCommand::Create {
            tenant,
            role,
            label,
        } => {
            let tenant: TenantId = tenant.parse().map_err(|e| format!("--tenant: {e}"))?;
            let role: Role = role.parse().map_err(|e| format!("--role: {e}"))?;
            let token = fresh()?;
            let record = KeyRecord::new(&token, tenant, role, label.clone(), unix_ms_now());
            store.insert_key(&record).map_err(|e| e.to_string())?;
            println!(
                "created key {} (tenant {}, role {})",
                record.id, record.tenant, record.role
            );
            println!("{}", token.reveal());
            Ok(())
        }
        KeysCommand::List => {
            let keys = store.keys().map_err(|e| e.to_string())?;
            println!(
                "{:<16}  {:<20}  {:<8}  {:<8}  label",
                "id", "tenant", "role", "state"
            );
            for k in &keys {
                let state = if k.revoked_at_ms.is_some() {
                    "revoked"
                } else {
                    "active"
                };
                println!(
                    "{:<16}  {:<20}  {:<8}  {:<8}  {}",
                    k.id, k.tenant, k.role, state, k.label
                );
            }
            Ok(())
        }
        KeysCommand::Revoke { id } => {
            let id: KeyId = id.parse().map_err(|e| format!("{e}"))?;
            match store
                .revoke_key(&id, unix_ms_now())
                .map_err(|e| e.to_string())?
            {
                Some(_) => {
                    println!("revoked key {id}");
                    Ok(())
                }
                None => Err(format!("no key {id}")),
            }
        }
        KeysCommand::Token => unreachable!("handled above"),
    }
}

fn fresh() -> Result<ApiToken, String> {
    ApiToken::generate().map_err(|e| format!("no random source: {e}"))
}

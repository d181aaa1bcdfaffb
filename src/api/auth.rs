//! Authentication on the wire: the gate middleware (every `/v1` route and `/metrics`), the
//! [`Caller`] extractor handlers take, key management (`/v1/keys`, admin only) and stream
//! tickets for browsers.
//!
//! A request is authenticated by `Authorization: Bearer msk_…` or, for a stream upgrade
//! only, by `?ticket=` from `POST /v1/sessions/{id}/stream-ticket`. The key is checked once
//! at the upgrade, never per WebSocket message. Refusals: 401 with `WWW-Authenticate:
//! Bearer`, 403 for a role, 429 with `Retry-After` for rates. No token, ticket or key secret
//! is logged (spans carry the path without its query) or counted.

use std::net::SocketAddr;
use std::time::Instant;

use axum::Json;
use axum::extract::{ConnectInfo, FromRequestParts, Path, State};
use axum::http::request::Parts;
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::problem::{ApiError, ApiJson, Problem, ProblemType};
use super::routes::lookup;
use crate::app::AppState;
use crate::auth::{
    ApiToken, Attempt, AuthError, KeyId, KeyRecord, Principal, Refusal, Role, TenantId,
};

/// The authenticated caller of a request (put there by [`gate`]).
#[derive(Debug, Clone)]
pub struct Caller(pub Principal);

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        parts
            .extensions
            .get::<Principal>()
            .cloned()
            .map(Caller)
            .ok_or_else(|| {
                ApiError::plain(
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "the request bypassed the access gate",
                )
            })
    }
}

impl From<Refusal> for ApiError {
    fn from(r: Refusal) -> Self {
        match r {
            Refusal::Unauthenticated(e) => {
                ApiError::new(ProblemType::Unauthorized, e.to_string(), "authorization")
            }
            Refusal::Forbidden(why) => ApiError::new(ProblemType::Forbidden, why, ""),
            Refusal::TooManyFailures(wait) => ApiError::new(
                ProblemType::RateLimited,
                "too many failed authentications from this address; wait before retrying",
                "authorization",
            )
            .retry_after(wait.0),
            Refusal::RateLimited(wait) => ApiError::new(
                ProblemType::RateLimited,
                "the tenant is over its request rate; slow down",
                "",
            )
            .retry_after(wait.0),
        }
    }
}

/// The access gate: authenticates `/v1/*` and `/metrics`, checks the role, counts rates, and
/// hands the [`Principal`] to the handler. `/healthz`, `/readyz` and `/openapi.json` stay open.
pub async fn gate(
    State(app): State<AppState>,
    mut req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let path = req.uri().path();
    if !(path.starts_with("/v1/") || path == "/metrics") {
        return next.run(req).await;
    }
    let writes = crate::auth::writes(
        matches!(*req.method(), Method::GET | Method::HEAD),
        req.headers().contains_key(header::UPGRADE),
        path,
    );
    let ticket = req
        .uri()
        .query()
        .and_then(|q| q.split('&').find_map(|kv| kv.strip_prefix("ticket=")));
    let attempt = Attempt {
        writes,
        path,
        authorization: req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok()),
        ticket,
        client: req
            .extensions()
            .get::<ConnectInfo<SocketAddr>>()
            .map(|c| c.0.ip()),
    };
    match app.gate.check(&attempt, Instant::now()) {
        Ok(principal) => {
            req.extensions_mut().insert(principal);
            next.run(req).await
        }
        Err(refusal) => {
            let reason = match refusal {
                Refusal::Unauthenticated(_) => "unauthenticated",
                Refusal::Forbidden(_) => "forbidden",
                Refusal::TooManyFailures(_) => "auth_failures",
                Refusal::RateLimited(_) => "rate_limited",
            };
            app.metrics.auth_refusals.with_label_values(&[reason]).inc();
            let mut res = ApiError::from(refusal).into_response();
            if let Refusal::Unauthenticated(e) = refusal {
                let challenge = match e {
                    AuthError::Missing => r#"Bearer realm="microswim""#,
                    AuthError::Invalid => r#"Bearer realm="microswim", error="invalid_token""#,
                };
                res.headers_mut().insert(
                    header::WWW_AUTHENTICATE,
                    HeaderValue::from_static(challenge),
                );
            }
            res
        }
    }
}

/// A key as listed (the secret is never shown again).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct KeyDto {
    /// Public id (the 16 hex digits after `msk_`).
    #[schema(example = "3f9a0c1d2b4e5f60")]
    pub id: String,
    /// Owner.
    #[schema(example = "lab-a")]
    pub tenant: String,
    /// `admin`, `operator` or `viewer`.
    #[schema(example = "operator")]
    pub role: String,
    /// Free text.
    pub label: String,
    /// Creation time, Unix ms.
    pub created_at_ms: i64,
    /// Revocation time, Unix ms (absent while the key is valid).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub revoked_at_ms: Option<i64>,
}

impl From<&KeyRecord> for KeyDto {
    fn from(r: &KeyRecord) -> Self {
        KeyDto {
            id: r.id.to_string(),
            tenant: r.tenant.to_string(),
            role: r.role.to_string(),
            label: r.label.clone(),
            created_at_ms: r.created_at_ms,
            revoked_at_ms: r.revoked_at_ms,
        }
    }
}

/// `GET /v1/keys`.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct KeyList {
    /// Every key of the store, revoked ones included, by id.
    pub keys: Vec<KeyDto>,
}

/// `POST /v1/keys`.
#[derive(Debug, Clone, PartialEq, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateKey {
    /// Owner: 1–63 characters of `a-z 0-9 _ -`, starting with a letter or digit.
    #[schema(pattern = "^[a-z0-9][a-z0-9_-]{0,62}$", example = "lab-a")]
    pub tenant: String,
    /// Powers.
    #[schema(example = "operator")]
    pub role: RoleDto,
    /// Free text (who holds the key), at most 200 characters.
    #[serde(default)]
    #[schema(max_length = 200)]
    pub label: String,
}

/// A role on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum RoleDto {
    /// Everything, every tenant, key management.
    Admin,
    /// Read and write its own tenant.
    Operator,
    /// Read its own tenant.
    Viewer,
}

impl From<RoleDto> for Role {
    fn from(r: RoleDto) -> Role {
        match r {
            RoleDto::Admin => Role::Admin,
            RoleDto::Operator => Role::Operator,
            RoleDto::Viewer => Role::Viewer,
        }
    }
}

/// A new key with its token, shown this once.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct CreatedKey {
    /// The key.
    #[serde(flatten)]
    pub key: KeyDto,
    /// `msk_<id>_<secret>`: send as `Authorization: Bearer <token>`. Not retrievable later.
    pub token: String,
}

fn store_of(app: &AppState) -> Result<&std::sync::Arc<crate::store::Store>, ApiError> {
    app.registry.store().ok_or_else(|| {
        ApiError::new(
            ProblemType::NoStore,
            "keys live in the store; this service runs without one (db_path is empty)",
            "",
        )
    })
}

/// List API keys (admin).
#[utoipa::path(
    get, path = "/v1/keys", tag = "keys",
    responses(
        (status = 200, description = "Every key, revoked ones included", body = KeyList),
        (status = 401, description = "No valid key", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "Not an admin key", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn list_keys(State(app): State<AppState>) -> Result<Json<KeyList>, ApiError> {
    let store = store_of(&app)?.clone();
    let keys = tokio::task::spawn_blocking(move || store.keys())
        .await
        .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(|e| ApiError::from(e).context("the key store"))?;
    Ok(Json(KeyList {
        keys: keys.iter().map(KeyDto::from).collect(),
    }))
}

/// Create an API key (admin); the token is in this answer only.
#[utoipa::path(
    post, path = "/v1/keys", tag = "keys",
    request_body = CreateKey,
    responses(
        (status = 201, description = "The key and its token (shown once)", body = CreatedKey),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body too large", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "No valid key", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "Not an admin key", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid tenant, role or label", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn create_key(
    State(app): State<AppState>,
    ApiJson(req): ApiJson<CreateKey>,
) -> Result<Response, ApiError> {
    let tenant: TenantId = req.tenant.parse().map_err(|e: crate::auth::ParseError| {
        ApiError::new(ProblemType::InvalidField, e.to_string(), "tenant")
    })?;
    if req.label.chars().count() > 200 {
        return Err(ApiError::new(
            ProblemType::InvalidField,
            "at most 200 characters",
            "label",
        ));
    }
    let store = store_of(&app)?.clone();
    let token = ApiToken::generate().map_err(|e| {
        ApiError::plain(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("no random source: {e}"),
        )
    })?;
    let record = KeyRecord::new(
        &token,
        tenant,
        req.role.into(),
        req.label,
        crate::store::unix_ms_now(),
    );
    let stored = record.clone();
    tokio::task::spawn_blocking(move || store.insert_key(&stored))
        .await
        .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(|e| ApiError::from(e).context("the key store"))?;
    app.gate.put_key(record.clone());
    tracing::info!(key = %record.id, tenant = %record.tenant, role = %record.role, "API key created");
    Ok((
        StatusCode::CREATED,
        Json(CreatedKey {
            key: KeyDto::from(&record),
            token: token.reveal(),
        }),
    )
        .into_response())
}

/// Revoke an API key (admin): it authenticates nothing from now on; it stays listed.
#[utoipa::path(
    delete, path = "/v1/keys/{id}", tag = "keys",
    params(("id" = String, Path, description = "Key id (16 hex digits)", pattern = "^[0-9a-f]{16}$")),
    responses(
        (status = 200, description = "The revoked key", body = KeyDto),
        (status = 401, description = "No valid key", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "Not an admin key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such key", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The service runs without a store", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn revoke_key(
    State(app): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<KeyDto>, ApiError> {
    let not_found = || ApiError::new(ProblemType::KeyNotFound, "no such key", "id");
    let id: KeyId = id.parse().map_err(|_| not_found())?;
    let store = store_of(&app)?.clone();
    let revoked =
        tokio::task::spawn_blocking(move || store.revoke_key(&id, crate::store::unix_ms_now()))
            .await
            .map_err(|e| ApiError::plain(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
            .map_err(|e| ApiError::from(e).context("the key store"))?
            .ok_or_else(not_found)?;
    app.gate.put_key(revoked.clone());
    tracing::info!(key = %revoked.id, "API key revoked");
    Ok(Json(KeyDto::from(&revoked)))
}

/// A stream ticket.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct TicketDto {
    /// Single-use; valid for `expires_in_secs`.
    pub ticket: String,
    /// Validity, s.
    pub expires_in_secs: u64,
    /// The stream URL with the ticket (path and query).
    pub url: String,
}

/// The query of a WebSocket upgrade (`/stream`, `/watch`): `?covariance=` and the
/// `?ticket=` of browsers, which cannot set `Authorization` on a WebSocket (the access gate
/// reads it); any other parameter is refused with 400.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    /// Include the full 6×6 covariance in each estimate (default false).
    #[serde(default)]
    pub covariance: bool,
    /// A ticket from `POST /v1/sessions/{id}/stream-ticket`, instead of the header.
    pub ticket: Option<String>,
}

/// Get a single-use ticket to open the session's stream without an `Authorization` header
/// (for browsers), valid 30 s.
#[utoipa::path(
    post, path = "/v1/sessions/{id}/stream-ticket", tag = "stream",
    params(("id" = String, Path, description = "Session id (UUID)")),
    responses(
        (status = 201, description = "A ticket for `GET /v1/sessions/{id}/stream?ticket=…`", body = TicketDto),
        (status = 401, description = "No valid key", body = Problem, content_type = "application/problem+json"),
        (status = 403, description = "A viewer key", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown session", body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Too many outstanding tickets", body = Problem, content_type = "application/problem+json"),
    )
)]
pub async fn stream_ticket(
    State(app): State<AppState>,
    Caller(caller): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let session = lookup(&app, &caller, &id).await?;
    let id = session.id();
    let id = id.as_str();
    let t = app
        .gate
        .tickets()
        .issue(&caller, id, Instant::now())
        .ok_or_else(|| {
            ApiError::plain(
                StatusCode::SERVICE_UNAVAILABLE,
                "too many outstanding stream tickets; retry shortly",
            )
            .retry_after(5)
        })?;
    Ok((
        StatusCode::CREATED,
        Json(TicketDto {
            url: format!("/v1/sessions/{id}/stream?ticket={}", t.ticket),
            ticket: t.ticket,
            expires_in_secs: t.expires_in_secs,
        }),
    )
        .into_response())
}

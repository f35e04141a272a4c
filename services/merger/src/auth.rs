//! Who may read the merger's HTTP API: optional bearer tokens (RFC 6750), each granting
//! every map or a list of maps, and the request guards every answer passes first.
//!
//! Tokens come from a file of `ID TOKEN MAPS [admin]` lines (`MAPS`: `*` or a comma list;
//! `admin`: the holder may also delete, finish and reopen its maps; `#` comments), the format `terrainmesh
//! deploy acl` writes. With tokens, `/maps` lists only
//! the maps a token grants, `/maps/{map}/**` of another map is 403, `/metrics` needs a
//! token for every map, and a missing or unknown token is 401 with `WWW-Authenticate:
//! Bearer`. The token travels in `Authorization: Bearer TOKEN`, or, for browsers' event
//! streams and the viewer pages which cannot set headers, in an `access_token` query
//! parameter (RFC 6750 2.3). `/healthz`, `/readyz` and the static pages (`/`,
//! `/maps/{map}/view`, `/static/*`, which hold no map data) stay open.

use axum::extract::{Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::BTreeSet;
use std::path::Path;
use std::sync::Arc;
use terrainmesh_runtime::Metrics;

/// A malformed token file.
#[derive(Debug, thiserror::Error)]
pub enum TokenFileError {
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("line {line}: {reason}")]
    Line { line: usize, reason: String },
}

/// What a token lets its holder read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Access {
    /// Every map, and `/metrics`.
    All,
    /// These maps only.
    Maps(Arc<BTreeSet<String>>),
}

impl Access {
    pub fn allows(&self, map: &str) -> bool {
        match self {
            Access::All => true,
            Access::Maps(m) => m.contains(map),
        }
    }
}

#[derive(Debug, Clone)]
struct Entry {
    id: String,
    token: Vec<u8>,
    access: Access,
    /// May delete the maps it grants (`DELETE /maps/{map}`).
    admin: bool,
}

/// The merger's bearer tokens.
#[derive(Debug, Clone)]
pub struct HttpTokens {
    entries: Arc<Vec<Entry>>,
}

/// Shortest token accepted from the file (hex of 16 random bytes).
pub const MIN_TOKEN_CHARS: usize = 32;

impl HttpTokens {
    pub fn from_file(path: &Path) -> Result<Self, TokenFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenFileError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text)
    }

    pub fn parse(text: &str) -> Result<Self, TokenFileError> {
        let mut entries = Vec::new();
        let mut seen = BTreeSet::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |reason: String| TokenFileError::Line {
                line: n + 1,
                reason,
            };
            let w: Vec<&str> = line.split_whitespace().collect();
            let (id, token, maps, admin) = match w[..] {
                [id, token, maps] => (id, token, maps, false),
                [id, token, maps, "admin"] => (id, token, maps, true),
                [_, _, _, other] => {
                    return Err(bad(format!(
                        "the fourth field may only be `admin`, not `{other}`"
                    )));
                }
                _ => return Err(bad("expected ID TOKEN MAPS [admin]".into())),
            };
            if token.len() < MIN_TOKEN_CHARS || !token.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(bad(format!(
                    "the token of `{id}` is shorter than {MIN_TOKEN_CHARS} characters or not printable"
                )));
            }
            if !seen.insert(token.to_owned()) {
                return Err(bad(format!("the token of `{id}` is used twice")));
            }
            let access = if maps == "*" {
                Access::All
            } else {
                let m: BTreeSet<String> = maps.split(',').map(str::to_owned).collect();
                if let Some(bad_id) = m.iter().find(|m| !terrainmesh_proto::keys::valid_id(m)) {
                    return Err(bad(format!("`{bad_id}` is not a map id")));
                }
                Access::Maps(Arc::new(m))
            };
            entries.push(Entry {
                id: id.to_owned(),
                token: token.as_bytes().to_vec(),
                access,
                admin,
            });
        }
        Ok(Self {
            entries: Arc::new(entries),
        })
    }

    /// (holder id, token) of every entry, in file order.
    pub fn holders(&self) -> impl Iterator<Item = (&str, &str)> {
        self.entries.iter().map(|e| {
            (
                e.id.as_str(),
                std::str::from_utf8(&e.token).unwrap_or_default(),
            )
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The holder and access of `token`; every entry is compared in full, so the time
    /// taken does not tell how much of a guess was right.
    fn find(&self, token: &[u8]) -> Option<&Entry> {
        let mut found = None;
        for e in self.entries.iter() {
            if constant_time_eq(&e.token, token) {
                found = Some(e);
            }
        }
        found
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn json_error(status: StatusCode, message: &str) -> Response {
    (status, axum::Json(serde_json::json!({ "error": message }))).into_response()
}

/// The longest request URI answered (longer: 414).
pub const MAX_URI_BYTES: usize = 8 * 1024;

/// Every request first: a URI too long is 414, a request with a body (this API is
/// read-only) 413; both counted in `terrainmesh_http_refused_total`.
pub async fn guard_request(State(metrics): State<Metrics>, req: Request, next: Next) -> Response {
    if req.uri().to_string().len() > MAX_URI_BYTES {
        metrics.http_refuse("too_large");
        return json_error(
            StatusCode::URI_TOO_LONG,
            &format!("request URI longer than {MAX_URI_BYTES} bytes"),
        );
    }
    let has_body = req.headers().contains_key(header::TRANSFER_ENCODING)
        || req
            .headers()
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.trim() != "0");
    if has_body {
        metrics.http_refuse("too_large");
        return json_error(
            StatusCode::PAYLOAD_TOO_LARGE,
            "this API is read-only and takes no request body",
        );
    }
    next.run(req).await
}

#[derive(Debug, Clone)]
pub struct AuthState {
    pub tokens: HttpTokens,
    pub metrics: Metrics,
}

/// Which access a path needs: `None` open, `Some(None)` any valid token (the map list,
/// filtered), `Some(Some(map))` that map, and `/metrics` every map.
fn needs(path: &str) -> Option<Option<&str>> {
    if matches!(path, "/" | "/healthz" | "/readyz") || path.starts_with("/static/") {
        return None;
    }
    let Some(rest) = path.strip_prefix("/maps/") else {
        return Some(None);
    };
    let (map, tail) = rest.split_once('/').unwrap_or((rest, ""));
    if tail == "view" {
        return None;
    }
    Some(Some(map))
}

fn bearer_token(req: &Request) -> Option<String> {
    if let Some(v) = req.headers().get(header::AUTHORIZATION) {
        let v = v.to_str().ok()?;
        let (scheme, token) = v.split_once(' ')?;
        return scheme
            .eq_ignore_ascii_case("bearer")
            .then(|| token.trim().to_owned());
    }
    req.uri().query().and_then(|q| {
        q.split('&')
            .find_map(|kv| kv.strip_prefix("access_token="))
            .map(str::to_owned)
    })
}

fn unauthorized(metrics: &Metrics, reason: &str, error: &str, message: &str) -> Response {
    metrics.http_refuse(reason);
    let mut r = json_error(StatusCode::UNAUTHORIZED, message);
    let challenge = format!("Bearer realm=\"terrainmesh\", error=\"{error}\"");
    if let Ok(v) = HeaderValue::from_str(&challenge) {
        r.headers_mut().insert(header::WWW_AUTHENTICATE, v);
    }
    r
}

/// The bearer-token check (installed only when the merger has tokens); the granted
/// [`Access`] goes into the request's extensions for the map list.
pub async fn require_token(State(s): State<AuthState>, mut req: Request, next: Next) -> Response {
    let path = req.uri().path().to_owned();
    let Some(need) = needs(&path) else {
        return next.run(req).await;
    };
    let Some(token) = bearer_token(&req) else {
        return unauthorized(
            &s.metrics,
            "no_token",
            "invalid_request",
            "this map server needs a bearer token (Authorization: Bearer TOKEN)",
        );
    };
    let Some(entry) = s.tokens.find(token.as_bytes()) else {
        return unauthorized(
            &s.metrics,
            "invalid_token",
            "invalid_token",
            "unknown bearer token",
        );
    };
    let allowed = match need {
        None if path == "/metrics" => entry.access == Access::All,
        None => true,
        Some(map) => entry.access.allows(map),
    };
    if !allowed {
        s.metrics.http_refuse("forbidden_map");
        let what = need.map_or_else(|| "/metrics".to_owned(), |m| format!("map `{m}`"));
        return json_error(
            StatusCode::FORBIDDEN,
            &format!("the token of `{}` does not grant {what}", entry.id),
        );
    }
    let changes = matches!(
        *req.method(),
        axum::http::Method::DELETE | axum::http::Method::POST
    );
    if changes && !entry.admin {
        s.metrics.http_refuse("not_admin");
        return json_error(
            StatusCode::FORBIDDEN,
            &format!(
                "the token of `{}` may not delete, finish or reopen maps (it has no admin \
                 grant: `admin` after its maps in the token file, `admin = true` in the fleet)",
                entry.id
            ),
        );
    }
    tracing::debug!(holder = %entry.id, %path, "authorized");
    req.extensions_mut().insert(entry.access.clone());
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    const A: &str = "0123456789abcdef0123456789abcdef";
    const B: &str = "fedcba9876543210fedcba9876543210";

    #[test]
    fn token_files_parse_and_refuse_what_is_wrong() {
        let t = HttpTokens::parse(&format!("# c\nops {A} *\ngs {B} north,south\n")).expect("ok");
        assert_eq!(t.len(), 2);
        assert_eq!(t.find(A.as_bytes()).map(|e| &e.access), Some(&Access::All));
        let gs = t.find(B.as_bytes()).expect("gs");
        assert!(gs.access.allows("south") && !gs.access.allows("east"));
        assert!(t.find(&A.as_bytes()[..31]).is_none());
        assert!(HttpTokens::parse("ops short *").is_err());
        assert!(HttpTokens::parse(&format!("a {A} *\nb {A} *")).is_err());
        assert!(HttpTokens::parse(&format!("a {A} no/map")).is_err());
        assert!(HttpTokens::parse(&format!("a {A}")).is_err());
        assert!(!gs.admin && !t.find(A.as_bytes()).expect("ops").admin);
        let t = HttpTokens::parse(&format!("ops {A} * admin\n")).expect("admin");
        assert!(t.find(A.as_bytes()).expect("ops").admin);
        assert!(HttpTokens::parse(&format!("ops {A} * root")).is_err());
    }

    #[test]
    fn paths_and_what_they_need() {
        assert_eq!(needs("/healthz"), None);
        assert_eq!(needs("/static/three.module.js"), None);
        assert_eq!(needs("/maps/north/view"), None);
        assert_eq!(needs("/maps"), Some(None));
        assert_eq!(needs("/metrics"), Some(None));
        assert_eq!(needs("/maps/north"), Some(Some("north")));
        assert_eq!(needs("/maps/north/tiles/0/0/0.glb"), Some(Some("north")));
        assert_eq!(needs("/maps/../../etc/passwd"), Some(Some("..")));
    }
}

//! What stands between the lab network (and the operator's own browser) and the API handlers:
//!
//! - **Host** (DNS rebinding): a request whose `Host` names this daemon by a DNS name it was not
//!   told about is refused with 421. IP literals and `localhost` always pass: a browser sends
//!   `Host: 192.168.1.5:8080` only to a server it reached at that address, so only a *name* can be
//!   rebound to this machine. Other names go in `[api] allowed_hosts`.
//! - **Origin** (cross-site requests): a request that carries an `Origin` other than the page's own
//!   (same host and port as `Host`) or one in `[api] allowed_origins` is refused with 403, reads
//!   included; a mutating request a browser marks `Sec-Fetch-Site: cross-site`/`same-site` without
//!   an `Origin` is refused too. Allowed foreign origins get CORS headers and their preflight.
//! - **Content type** (CSRF by "simple" requests): every POST must be `application/json` (415
//!   otherwise); handlers then require a JSON body (`{}` where nothing is needed). A browser can
//!   send `application/json` cross-site only after a CORS preflight, which is refused.
//! - **Errors**: every 4xx/5xx leaves as `{"error": "<code>", "message": "…"}` with
//!   `application/json`, including the router's own 404/405, the body limit's 413 and path
//!   parameter rejections.
//! - **Concurrency**: [`LimitedListener`] caps open connections; one over the cap is answered
//!   `503` JSON and closed at once, so a burst cannot grow the daemon's memory without bound.
//!
//! Every refusal is logged (at 1, 2, 4, 8, … occurrences per kind) and counted
//! (`fieldpilot_api_refused_requests_total{reason}` in `/metrics`).

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// The guard's configuration (from `[api]`) and its refusal counters.
#[derive(Debug, Default)]
pub struct Guard {
    /// Extra DNS names this daemon answers to (lower case, no port).
    allowed_hosts: Vec<String>,
    /// Extra origins allowed to call the API (`scheme://host[:port]`, lower case).
    allowed_origins: Vec<String>,
    /// Refusals by reason.
    pub refused: Mutex<BTreeMap<&'static str, u64>>,
    /// Connections turned away by the connection limit.
    pub over_limit: AtomicUsize,
}

impl Guard {
    pub fn new(allowed_hosts: &[String], allowed_origins: &[String]) -> Guard {
        Guard {
            allowed_hosts: allowed_hosts
                .iter()
                .map(|h| h.to_ascii_lowercase())
                .collect(),
            allowed_origins: allowed_origins
                .iter()
                .map(|o| o.trim_end_matches('/').to_ascii_lowercase())
                .collect(),
            ..Guard::default()
        }
    }

    /// Whether `Host` (as sent, `name[:port]` or `[v6][:port]`) names this daemon.
    pub fn host_allowed(&self, host: &str) -> bool {
        let name = host_name(host).to_ascii_lowercase();
        name.parse::<std::net::IpAddr>().is_ok()
            || name == "localhost"
            || name.ends_with(".localhost")
            || self.allowed_hosts.contains(&name)
    }

    /// Whether a request with this `Origin` and `Host` may be served.
    pub fn origin_allowed(&self, origin: &str, host: Option<&str>) -> bool {
        same_origin(origin, host) || self.is_allowed_foreign(origin)
    }

    fn is_allowed_foreign(&self, origin: &str) -> bool {
        self.allowed_origins
            .contains(&origin.trim_end_matches('/').to_ascii_lowercase())
    }

    fn refuse(&self, status: StatusCode, reason: &'static str, message: String) -> Response {
        let n = self.refused.lock().map_or(0, |mut m| {
            let n = m.entry(reason).or_insert(0);
            *n += 1;
            *n
        });
        if n.is_power_of_two() {
            tracing::warn!(reason, count = n, %message, "API request refused");
        }
        json_error(status, reason, &message)
    }
}

/// The host part of a `Host` header value.
fn host_name(host: &str) -> &str {
    if let Some(rest) = host.strip_prefix('[') {
        return rest.split(']').next().unwrap_or("");
    }
    match host.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => host,
    }
}

/// `Origin: http://h:p` is the page's own origin when `h:p` is the `Host` the request was sent to
/// (a missing port is the scheme's default).
fn same_origin(origin: &str, host: Option<&str>) -> bool {
    let Some(host) = host else { return false };
    let (authority, default_port) = if let Some(a) = origin.strip_prefix("http://") {
        (a, "80")
    } else if let Some(a) = origin.strip_prefix("https://") {
        (a, "443")
    } else {
        return false;
    };
    split_authority(authority.trim_end_matches('/'), default_port)
        == split_authority(host, default_port)
}

/// `host[:port]` or `[v6][:port]` → (lower-case host, port).
fn split_authority<'a>(a: &'a str, default_port: &'a str) -> (String, &'a str) {
    let name = host_name(a);
    let rest = a
        .strip_prefix('[')
        .and_then(|r| r.split_once(']'))
        .map_or_else(|| &a[name.len()..], |(_, after)| after);
    let port = rest.strip_prefix(':').filter(|p| !p.is_empty());
    (name.to_ascii_lowercase(), port.unwrap_or(default_port))
}

/// A JSON error response.
pub fn json_error(status: StatusCode, code: &str, message: &str) -> Response {
    (
        status,
        axum::Json(serde_json::json!({"error": code, "message": message})),
    )
        .into_response()
}

fn is_json(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
}

fn cors_headers(h: &mut HeaderMap, origin: &HeaderValue) {
    h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, origin.clone());
    h.insert(header::VARY, HeaderValue::from_static("Origin"));
    h.insert(
        header::ACCESS_CONTROL_ALLOW_METHODS,
        HeaderValue::from_static("GET, POST, DELETE"),
    );
    h.insert(
        header::ACCESS_CONTROL_ALLOW_HEADERS,
        HeaderValue::from_static("Content-Type, Authorization"),
    );
    h.insert(
        header::ACCESS_CONTROL_MAX_AGE,
        HeaderValue::from_static("600"),
    );
}

/// The middleware (outermost layer of the router).
pub async fn guard(State(g): State<Arc<Guard>>, req: Request, next: Next) -> Response {
    let headers = req.headers();
    let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
    if let Some(h) = host {
        if !g.host_allowed(h) {
            return g.refuse(
                StatusCode::MISDIRECTED_REQUEST,
                "misdirected_host",
                format!(
                    "Host {h:?} is not a name of this daemon (add it to [api] allowed_hosts if it is)"
                ),
            );
        }
    } else if headers.get(header::HOST).is_some() {
        return g.refuse(
            StatusCode::BAD_REQUEST,
            "bad_host",
            "the Host header is not text".into(),
        );
    }
    let mutating = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    let origin = headers.get(header::ORIGIN).cloned();
    let mut foreign_allowed = None;
    if let Some(o) = &origin {
        let text = o.to_str().unwrap_or("null");
        if !g.origin_allowed(text, host) {
            return g.refuse(
                StatusCode::FORBIDDEN,
                "forbidden_origin",
                format!(
                    "requests from {text:?} are not allowed (the daemon's own page is; add another origin to [api] allowed_origins)"
                ),
            );
        }
        if !same_origin(text, host) {
            foreign_allowed = Some(o.clone());
        }
    } else if mutating {
        let site = headers
            .get("sec-fetch-site")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("");
        if site.eq_ignore_ascii_case("cross-site") || site.eq_ignore_ascii_case("same-site") {
            return g.refuse(
                StatusCode::FORBIDDEN,
                "forbidden_origin",
                format!("a {site} request without an Origin is not allowed"),
            );
        }
    }
    if *req.method() == Method::OPTIONS {
        if let Some(o) = &foreign_allowed {
            let mut r = StatusCode::NO_CONTENT.into_response();
            cors_headers(r.headers_mut(), o);
            return r;
        }
    }
    if matches!(*req.method(), Method::POST | Method::PUT | Method::PATCH) && !is_json(headers) {
        let got = headers
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .unwrap_or("none")
            .to_string();
        return g.refuse(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("requests that change something must be Content-Type: application/json (got {got}), with a JSON body ({{}} where nothing is needed)"),
        );
    }
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let mut resp = json_errors(next.run(req).await, &method, &path).await;
    if let Some(o) = &foreign_allowed {
        cors_headers(resp.headers_mut(), o);
    }
    resp
}

/// Turns an error response that is not JSON (the router's 404/405, the body limit's 413, an
/// extractor's rejection) into the API's JSON error body.
async fn json_errors(resp: Response, method: &Method, path: &str) -> Response {
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) || is_json(resp.headers()) {
        return resp;
    }
    let (mut head, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let (code, default) = match status {
        StatusCode::BAD_REQUEST => ("malformed", "malformed request".to_string()),
        StatusCode::NOT_FOUND => ("not_found", format!("no such path: {path}")),
        StatusCode::METHOD_NOT_ALLOWED => (
            "method_not_allowed",
            format!("{method} is not allowed on {path}"),
        ),
        StatusCode::PAYLOAD_TOO_LARGE => (
            "payload_too_large",
            "the request body is larger than 16 KiB".to_string(),
        ),
        StatusCode::UNSUPPORTED_MEDIA_TYPE => (
            "unsupported_media_type",
            "the body must be application/json".to_string(),
        ),
        StatusCode::UNPROCESSABLE_ENTITY => ("invalid", "invalid request".to_string()),
        s if s.is_server_error() => ("internal", "internal error".to_string()),
        _ => (
            "error",
            status.canonical_reason().unwrap_or("error").to_string(),
        ),
    };
    let message = if text.is_empty() || status == StatusCode::PAYLOAD_TOO_LARGE {
        default
    } else {
        text
    };
    let body = serde_json::json!({"error": code, "message": message}).to_string();
    head.headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    head.headers.remove(header::CONTENT_LENGTH);
    Response::from_parts(head, Body::from(body))
}

/// The kernel's queue of connections not yet accepted. tokio binds with 128 (`SOMAXCONN` of the
/// C headers): a burst of a few hundred connections then overflows it and the kernel drops the
/// rest, which clients see as connections that hang for seconds and fail (measured with
/// `cargo bench --bench api_load`). With a deeper queue the daemon accepts them all and answers
/// those over `max_connections` with a 503 at once.
pub const LISTEN_BACKLOG: i32 = 1024;

/// Binds the API's TCP listener with [`LISTEN_BACKLOG`] (and SO_REUSEADDR, so a restarted daemon
/// gets its port back at once).
pub fn bind(addr: std::net::SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    use socket2::{Domain, Protocol, Socket, Type};
    let s = Socket::new(Domain::for_address(addr), Type::STREAM, Some(Protocol::TCP))?;
    s.set_reuse_address(true)?;
    s.set_nonblocking(true)?;
    s.bind(&addr.into())?;
    s.listen(LISTEN_BACKLOG)?;
    tokio::net::TcpListener::from_std(s.into())
}

/// A TCP listener for `axum::serve` that holds at most `max` connections open; one more is
/// answered `503` with a JSON body and closed without being read.
pub struct LimitedListener {
    inner: tokio::net::TcpListener,
    max: usize,
    open: Arc<AtomicUsize>,
    guard: Arc<Guard>,
}

impl LimitedListener {
    pub fn new(inner: tokio::net::TcpListener, max: usize, guard: Arc<Guard>) -> LimitedListener {
        LimitedListener {
            inner,
            max: max.max(1),
            open: Arc::new(AtomicUsize::new(0)),
            guard,
        }
    }
}

/// A connection counted by its [`LimitedListener`] until dropped.
pub struct Counted {
    stream: tokio::net::TcpStream,
    open: Arc<AtomicUsize>,
}

impl Drop for Counted {
    fn drop(&mut self) {
        self.open.fetch_sub(1, Ordering::AcqRel);
    }
}

impl tokio::io::AsyncRead for Counted {
    fn poll_read(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for Counted {
    fn poll_write(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.stream).poll_write(cx, buf)
    }
    fn poll_flush(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.stream).poll_flush(cx)
    }
    fn poll_shutdown(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

const BUSY: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nConnection: close\r\nRetry-After: 1\r\nContent-Length: 78\r\n\r\n{\"error\":\"too_many_connections\",\"message\":\"the daemon is at its connection limit\"}";

/// The address a request's connection came from (axum's `ConnectInfo` for [`LimitedListener`]).
#[derive(Clone, Copy, Debug)]
pub struct Remote(pub std::net::SocketAddr);

impl axum::extract::connect_info::Connected<axum::serve::IncomingStream<'_, LimitedListener>>
    for Remote
{
    fn connect_info(stream: axum::serve::IncomingStream<'_, LimitedListener>) -> Remote {
        Remote(*stream.remote_addr())
    }
}

impl axum::serve::Listener for LimitedListener {
    type Io = Counted;
    type Addr = std::net::SocketAddr;

    async fn accept(&mut self) -> (Counted, std::net::SocketAddr) {
        loop {
            let (stream, addr) = match self.inner.accept().await {
                Ok(x) => x,
                Err(e) => {
                    // Out of file descriptors and the like: wait instead of spinning.
                    tracing::warn!(error = %e, "accepting an API connection failed");
                    tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                    continue;
                }
            };
            if self.open.fetch_add(1, Ordering::AcqRel) >= self.max {
                self.open.fetch_sub(1, Ordering::AcqRel);
                let n = self.guard.over_limit.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(
                        max = self.max,
                        count = n,
                        "API connection limit reached: answering 503"
                    );
                }
                tokio::spawn(async move {
                    use tokio::io::AsyncWriteExt as _;
                    let mut s = stream;
                    let _ = tokio::time::timeout(std::time::Duration::from_secs(1), async {
                        let _ = s.write_all(BUSY).await;
                        let _ = s.shutdown().await;
                    })
                    .await;
                });
                continue;
            }
            let _ = stream.set_nodelay(true);
            return (
                Counted {
                    stream,
                    open: self.open.clone(),
                },
                addr,
            );
        }
    }

    fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.inner.local_addr()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts_that_cannot_be_rebound_pass_and_names_need_configuring() {
        let g = Guard::new(&["fieldpilot.lab".into()], &[]);
        for ok in [
            "127.0.0.1:8080",
            "[::1]:8080",
            "[::ffff:127.0.0.1]:8080",
            "192.168.1.5",
            "localhost:8080",
            "LOCALHOST",
            "app.localhost:8080",
            "fieldpilot.lab:8080",
            "FieldPilot.Lab",
        ] {
            assert!(g.host_allowed(ok), "{ok}");
        }
        for bad in [
            "evil.example:8080",
            "127.0.0.1.evil.example",
            "lab:8080",
            "",
        ] {
            assert!(!g.host_allowed(bad), "{bad}");
        }
    }

    #[test]
    fn same_origin_is_the_host_the_request_was_sent_to() {
        let g = Guard::new(&[], &["http://dash.lab:3000".into()]);
        let h = Some("127.0.0.1:8080");
        assert!(g.origin_allowed("http://127.0.0.1:8080", h));
        assert!(!g.origin_allowed("http://127.0.0.1:8081", h));
        assert!(!g.origin_allowed("http://localhost:8080", h));
        assert!(!g.origin_allowed("null", h));
        assert!(!g.origin_allowed("https://evil.example", h));
        assert!(g.origin_allowed("http://dash.lab:3000", h));
        assert!(g.origin_allowed("HTTP://DASH.LAB:3000/", h));
        assert!(g.origin_allowed("http://fieldpilot.lab", Some("fieldpilot.lab:80")));
        assert!(g.origin_allowed("http://fieldpilot.lab", Some("fieldpilot.lab")));
        assert!(g.origin_allowed("http://[::1]:8080", Some("[::1]:8080")));
        assert!(!g.origin_allowed("http://127.0.0.1:8080", None));
    }
}

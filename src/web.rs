//! The operator's web page, embedded in the binary (labs are often offline: no CDN, no build
//! step). `web/index.html`, `web/app.js` and `web/style.css` are plain files compiled in with
//! `include_str!`; the page reads `/api/v1/lab` once and then lives on `/api/v1/events`.

use axum::http::header;
use axum::response::IntoResponse;

const INDEX: &str = include_str!("../web/index.html");
const APP: &str = include_str!("../web/app.js");
const STYLE: &str = include_str!("../web/style.css");

/// `GET /`.
pub async fn index() -> impl IntoResponse {
    page("text/html; charset=utf-8", INDEX)
}

/// `GET /app.js`.
pub async fn app_js() -> impl IntoResponse {
    page("text/javascript; charset=utf-8", APP)
}

/// `GET /style.css`.
pub async fn style_css() -> impl IntoResponse {
    page("text/css; charset=utf-8", STYLE)
}

fn page(kind: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, kind),
            // The page changes with the binary: never serve a stale one after an upgrade.
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
}

//! The dashboard (`static/`), compiled into the binary so `filmline serve` needs no files
//! beside it. `server.static_dir` serves a directory instead (dashboard development).

use axum::http::{HeaderValue, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};

const FILES: &[(&str, &str, &[u8])] = &[
    ("/index.html", "text/html; charset=utf-8", include_bytes!("../../static/index.html")),
    ("/app.js", "text/javascript; charset=utf-8", include_bytes!("../../static/app.js")),
    ("/app.css", "text/css; charset=utf-8", include_bytes!("../../static/app.css")),
    (
        "/vendor/uplot/uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../../static/vendor/uplot/uPlot.iife.min.js"),
    ),
    (
        "/vendor/uplot/uPlot.min.css",
        "text/css; charset=utf-8",
        include_bytes!("../../static/vendor/uplot/uPlot.min.css"),
    ),
    ("/vendor/uplot/LICENSE", "text/plain; charset=utf-8", include_bytes!("../../static/vendor/uplot/LICENSE")),
    ("/vendor/uplot/VERSION", "text/plain; charset=utf-8", include_bytes!("../../static/vendor/uplot/VERSION")),
];

/// Content-Security-Policy of the dashboard: only its own scripts, styles and connections.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; \
                       connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'";

/// Serves an embedded file (`/` is the dashboard).
pub async fn serve(uri: Uri) -> Response {
    let path = match uri.path() {
        "/" => "/index.html",
        p => p,
    };
    match FILES.iter().find(|(p, _, _)| *p == path) {
        Some((_, ctype, body)) => {
            let mut r = (StatusCode::OK, *body).into_response();
            let h = r.headers_mut();
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
            h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
            h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
            h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
            r
        }
        None => (StatusCode::NOT_FOUND, "not found").into_response(),
    }
}

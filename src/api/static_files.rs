//! The dashboard (`static/`), compiled into the binary so `filmline serve` needs no files
//! beside it. `server.static_dir` serves a directory instead (dashboard development), with the
//! same headers, so a page the Content-Security-Policy would break fails there too.
//!
//! Both answer `GET` and `HEAD` only (anything else is 405 with `Allow: GET, HEAD`), and both sit
//! inside the API's middleware: their answers are counted in `/metrics`, and a refused write is
//! audited like any other.

use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, Uri, header};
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

/// The headers every dashboard file carries: revalidated on each load (a new build is seen at
/// once), the [`CSP`], and no content-type sniffing.
fn secure(h: &mut HeaderMap) {
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
}

/// 405 for a method other than `GET` or `HEAD`.
fn read_only(method: &Method) -> Option<Response> {
    if method == Method::GET || method == Method::HEAD {
        return None;
    }
    let mut r = (StatusCode::METHOD_NOT_ALLOWED, "the dashboard's files are read-only: GET or HEAD").into_response();
    r.headers_mut().insert(header::ALLOW, HeaderValue::from_static("GET, HEAD"));
    Some(r)
}

/// Serves an embedded file (`/` is the dashboard).
pub async fn serve(method: Method, uri: Uri) -> Response {
    if let Some(refused) = read_only(&method) {
        return refused;
    }
    let path = match uri.path() {
        "/" => "/index.html",
        p => p,
    };
    match FILES.iter().find(|(p, _, _)| *p == path) {
        Some((_, ctype, body)) => {
            let mut r = (StatusCode::OK, *body).into_response();
            let h = r.headers_mut();
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
            secure(h);
            r
        }
        None => (StatusCode::NOT_FOUND, "not found").into_response(),
    }
}

/// Serves the files of `dir` (`server.static_dir`) with the headers of the embedded ones.
pub fn dir(dir: &str) -> axum::Router {
    axum::Router::new()
        .fallback_service(tower_http::services::ServeDir::new(dir))
        .layer(axum::middleware::map_request(|req: axum::extract::Request| async move {
            match read_only(req.method()) {
                Some(refused) => Err(refused),
                None => Ok(req),
            }
        }))
        .layer(axum::middleware::map_response(|mut r: Response| async move {
            secure(r.headers_mut());
            r
        }))
}

//! The one API error: every failure is `{"error": {"code", "message", "field"}}` with a 4xx/5xx
//! status, and nothing was changed.

use crate::runtime::task::CommandError;
use axum::Json;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// An API error.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Machine-readable code: `invalid`, `wrong_mode`, `refused`, `wrong_state`, `not_found`,
    /// `unauthorized`, `forbidden`, `csrf`, `rate_limited`, `not_simulated`, `changed`,
    /// `last_admin`, `self`, `too_large`, `method_not_allowed`, `unavailable`, `internal`.
    pub code: &'static str,
    /// Human-readable text.
    pub message: String,
    /// The request field at fault.
    pub field: Option<String>,
    /// Already in the audit trail (the control task records its own rejections).
    pub audited: bool,
}

/// Response extension: this rejection is already audited.
#[derive(Debug, Clone, Copy)]
pub struct Audited;

#[derive(Serialize)]
struct Body<'a> {
    error: Inner<'a>,
}
#[derive(Serialize)]
struct Inner<'a> {
    code: &'a str,
    message: &'a str,
    field: Option<&'a str>,
}

impl ApiError {
    /// An error with a status, code and message.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self { status, code, message: message.into(), field: None, audited: false }
    }
    /// 400 `invalid` naming `field`.
    pub fn invalid(field: &str, message: impl Into<String>) -> Self {
        Self {
            status: StatusCode::BAD_REQUEST,
            code: "invalid",
            message: message.into(),
            field: Some(field.into()),
            audited: false,
        }
    }
    /// 404.
    pub fn not_found(field: &str, message: impl Into<String>) -> Self {
        Self {
            status: StatusCode::NOT_FOUND,
            code: "not_found",
            message: message.into(),
            field: Some(field.into()),
            audited: false,
        }
    }
    /// 401.
    pub fn unauthorized() -> Self {
        Self::new(StatusCode::UNAUTHORIZED, "unauthorized", "log in first (session cookie or bearer token)")
    }
    /// 403.
    pub fn forbidden(need: &str) -> Self {
        Self::new(StatusCode::FORBIDDEN, "forbidden", format!("needs the {need} role"))
    }
    /// 500, with the cause logged to stderr rather than shown.
    pub fn internal(e: impl std::fmt::Display) -> Self {
        eprintln!("internal error: {e}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error")
    }
    /// A historian error: a bad query argument names its field (400), a busy database is 503
    /// (try again), anything else internal.
    pub fn history(e: crate::history::HistoryError) -> Self {
        match e {
            crate::history::HistoryError::Invalid { field, message } => Self::invalid(field, message),
            e if e.is_busy() => {
                eprintln!("database busy: {e}");
                Self::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", "the database is busy; try again")
            }
            e => Self::internal(e),
        }
    }

    /// Marks the rejection as already in the audit trail (the handler wrote it).
    pub fn audited(mut self) -> Self {
        self.audited = true;
        self
    }

    /// With the field named.
    pub fn with_field(mut self, field: &str) -> Self {
        self.field = Some(field.into());
        self
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = Body { error: Inner { code: self.code, message: &self.message, field: self.field.as_deref() } };
        let mut resp = (self.status, Json(body)).into_response();
        if self.audited {
            resp.extensions_mut().insert(Audited);
        }
        resp
    }
}

impl From<CommandError> for ApiError {
    fn from(e: CommandError) -> Self {
        let status = match e.code {
            "invalid" => StatusCode::BAD_REQUEST,
            "wrong_mode" | "refused" | "not_simulated" | "wrong_state" | "changed" => StatusCode::CONFLICT,
            "not_found" => StatusCode::NOT_FOUND,
            "unavailable" => StatusCode::SERVICE_UNAVAILABLE,
            _ => StatusCode::BAD_REQUEST,
        };
        Self { status, code: e.code, message: e.message, field: e.field, audited: true }
    }
}

/// The field named in a serde message (``missing field `value` `` → `value`).
fn field_of(message: &str) -> Option<String> {
    let start = message.find('`')? + 1;
    let len = message[start..].find('`')?;
    Some(message[start..start + len].to_string())
}

/// The field of a JSON body error: serde's path (`mode: unknown variant …`, after axum's
/// "… into the target type: " for a wrong value, or "… as JSON: " for a syntax error inside a
/// field, such as a number too large for a double; a key missing in a nested object as
/// `object.key`), else the name in backticks (``missing field `value` ``).
fn json_field(text: &str) -> Option<String> {
    let rest = ["target type: ", "as JSON: "].iter().find_map(|p| text.split_once(p)).map_or(text, |(_, r)| r);
    if let Some((path, message)) = rest.split_once(": ")
        && !path.is_empty()
        && path != "."
        && path.chars().all(|c| c.is_ascii_alphanumeric() || "_.[]".contains(c))
    {
        // A key missing from a nested object is reported at the object: the key is named, as
        // at the top level. (An unknown key's path is the key's already.)
        if message.starts_with("missing field `")
            && let Some(key) = field_of(message)
        {
            return Some(format!("{path}.{key}"));
        }
        return Some(path.to_string());
    }
    field_of(rest)
}

/// Rust's type names in serde's "expected …", as a reader of the API says them.
const TYPE_WORDS: [(&str, &str); 12] = [
    ("usize", "a whole number ≥ 0"),
    ("u64", "a whole number ≥ 0"),
    ("u32", "a whole number ≥ 0"),
    ("u16", "a whole number ≥ 0"),
    ("u8", "a whole number ≥ 0"),
    ("isize", "a whole number"),
    ("i64", "a whole number"),
    ("i32", "a whole number"),
    ("i16", "a whole number"),
    ("i8", "a whole number"),
    ("f64", "a number"),
    ("f32", "a number"),
];

/// A JSON body error as its reader wants it: axum's "Failed to deserialize …" preamble dropped;
/// for a field's error also serde's position and Rust's type names, and the value given last
/// (`n2: invalid type: floating point `7.5`, expected usize at line 1 column 9` →
/// `n2: expected a whole number ≥ 0, got 7.5`). An error of the body itself (broken JSON)
/// keeps its position.
fn plain_json_message(text: &str) -> String {
    let rest = ["target type: ", "as JSON: "].iter().find_map(|p| text.split_once(p)).map_or(text, |(_, r)| r);
    let Some((path, message)) = rest
        .split_once(": ")
        .filter(|(p, _)| !p.is_empty() && p.chars().all(|c| c.is_ascii_alphanumeric() || "_.[]".contains(c)))
    else {
        return rest.to_string();
    };
    let message = match message.rfind(" at line ") {
        Some(at)
            if message[at + 9..].split_once(" column ").is_some_and(|(l, c)| {
                !l.is_empty() && !c.is_empty() && l.bytes().chain(c.bytes()).all(|b| b.is_ascii_digit())
            }) =>
        {
            &message[..at]
        }
        _ => message,
    };
    let Some((given, expected)) = ["invalid type: ", "invalid value: "]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|m| m.split_once(", expected "))
    else {
        return format!("{path}: {message}");
    };
    let expected = TYPE_WORDS.iter().find(|(t, _)| *t == expected).map_or(expected, |(_, w)| *w);
    // serde quotes a number in backticks (`floating point `7.5``) and a string in double quotes.
    let given = match (given.find('`'), given.rfind('`')) {
        (Some(a), Some(b)) if b > a => &given[a + 1..b],
        _ => match given.find('"') {
            Some(a) => &given[a..],
            None => match given {
                "map" => "an object",
                "sequence" => "a list",
                other => other,
            },
        },
    };
    format!("{path}: expected {expected}, got {given}")
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        let text = r.body_text();
        let status = r.status();
        let field = if status == StatusCode::UNSUPPORTED_MEDIA_TYPE {
            // "Expected request with `Content-Type: application/json`": the header is at fault.
            "content-type".into()
        } else {
            json_field(&text).unwrap_or_else(|| "body".into())
        };
        let code = if status == StatusCode::PAYLOAD_TOO_LARGE { "too_large" } else { "invalid" };
        let status = if status == StatusCode::PAYLOAD_TOO_LARGE { status } else { StatusCode::BAD_REQUEST };
        Self { status, code, message: plain_json_message(&text), field: Some(field), audited: false }
    }
}

/// The parameter a query-string error is about: serde's path after the prefix
/// (`Failed to deserialize query string: max_points: invalid digit …` → `max_points`), else the
/// name in backticks (``missing field `tags` ``).
fn query_field(text: &str) -> Option<String> {
    let rest = text.split_once("query string: ").map_or(text, |(_, r)| r);
    if let Some((name, _)) = rest.split_once(": ")
        && !name.is_empty()
        && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
    {
        return Some(name.to_string());
    }
    field_of(rest)
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        let text = r.body_text();
        Self::invalid(&query_field(&text).unwrap_or_else(|| "query".into()), text)
    }
}

/// A plain-text 4xx from the framework itself (a wrong method, a path that does not decode, a
/// WebSocket request without its upgrade headers) as the API's error body.
pub(super) fn from_framework(status: StatusCode, text: &str) -> ApiError {
    let text = text.trim();
    let said = || if text.is_empty() { status.to_string() } else { text.to_string() };
    let (code, field, message) = if status == StatusCode::METHOD_NOT_ALLOWED {
        ("method_not_allowed", "method", "this route does not take that method (see GET /api/v1/openapi.json)".into())
    } else if status == StatusCode::NOT_FOUND {
        ("not_found", "path", "no such API route".into())
    } else if text.to_ascii_lowercase().contains("upgrade") || text.contains("WebSocket") {
        ("invalid", "upgrade", said())
    } else if text.starts_with("Invalid URL") {
        ("invalid", "path", said())
    } else if status == StatusCode::UNSUPPORTED_MEDIA_TYPE {
        ("invalid", "content-type", said())
    } else {
        ("invalid", "request", said())
    };
    ApiError::new(status, code, message).with_field(field)
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        Self::invalid("path", r.body_text())
    }
}

#[cfg(test)]
mod tests {
    use super::plain_json_message;

    #[test]
    fn a_json_field_error_reads_as_what_was_expected_and_what_came() {
        let pre = "Failed to deserialize the JSON body into the target type: ";
        for (text, want) in [
            (
                "n2: invalid type: floating point `7.5`, expected usize at line 1 column 9",
                "n2: expected a whole number ≥ 0, got 7.5",
            ),
            (
                "n2: invalid value: integer `-1`, expected usize at line 1 column 8",
                "n2: expected a whole number ≥ 0, got -1",
            ),
            (
                "value: invalid type: string \"75\", expected f64 at line 1 column 13",
                "value: expected a number, got \"75\"",
            ),
            ("lambda: invalid type: map, expected f64 at line 1 column 11", "lambda: expected a number, got an object"),
            (
                "enabled: invalid type: integer `1`, expected a boolean at line 1 column 12",
                "enabled: expected a boolean, got 1",
            ),
            (
                "mode: unknown variant `AUTOX`, expected one of `MAN`, `AUTO`, `CAS` at line 1 column 16",
                "mode: unknown variant `AUTOX`, expected one of `MAN`, `AUTO`, `CAS`",
            ),
            ("missing field `value` at line 1 column 2", "missing field `value` at line 1 column 2"),
        ] {
            assert_eq!(plain_json_message(&format!("{pre}{text}")), want, "{text}");
        }
        // Broken JSON: the position is what there is to go by.
        let broken = "Failed to parse the request body as JSON: expected `,` or `}` at line 1 column 15";
        assert_eq!(plain_json_message(broken), "expected `,` or `}` at line 1 column 15");
        assert_eq!(
            plain_json_message(
                "Failed to parse the request body as JSON: value: number out of range at line 1 column 16"
            ),
            "value: number out of range"
        );
    }
}

//! Product grades (`/api/v1/grades`): named setpoints of a film grade, kept in the historian,
//! that an operator puts into force in one audited step. The control task applies them
//! ([`crate::runtime::task::GradeRequest`]: both loops or neither) and shows the grade in force.

use super::auth::{Engineer, Operator, User};
use super::error::ApiError;
use super::{ApiContext, ApiJson};
use crate::history::queries;
use crate::runtime::task::{GradeRequest, Request};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};

/// Longest grade name (characters).
pub const NAME_MAX: usize = 40;
/// Longest description (characters).
pub const DESCRIPTION_MAX: usize = 200;

/// A grade as the API shows it.
#[derive(Debug, Serialize)]
pub struct GradeDto {
    /// Name.
    pub name: String,
    /// Thin-film setpoint (µm).
    pub thin_um: f64,
    /// Thick-sheet setpoint (µm).
    pub thick_um: f64,
    /// Thin-film ramp rate (µm/min); `null`: at once.
    pub ramp_per_min: Option<f64>,
    /// What it is.
    pub description: String,
    /// Last saved (RFC 3339, line time).
    pub updated: String,
    /// By whom.
    pub updated_by: String,
}

impl From<queries::GradeRow> for GradeDto {
    fn from(g: queries::GradeRow) -> Self {
        Self {
            updated: super::rfc3339(g.updated_ms),
            name: g.name,
            thin_um: g.thin_um,
            thick_um: g.thick_um,
            ramp_per_min: g.ramp_um_per_min,
            description: g.description,
            updated_by: g.updated_by,
        }
    }
}

/// `PUT /api/v1/grades/{name}` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GradeBody {
    /// Thin-film setpoint (µm), within the outer loop's setpoint limits.
    pub thin_um: f64,
    /// Thick-sheet setpoint (µm), within the inner loop's; default `thin_um` times the nominal
    /// stretch (`cascade.outer.scaling`: `out_nominal / pv_nominal`), to 0.1 µm.
    #[serde(default)]
    pub thick_um: Option<f64>,
    /// Thin-film ramp rate (µm/min, > 0); absent: at once.
    #[serde(default)]
    pub ramp_per_min: Option<f64>,
    /// What it is (at most 200 characters).
    #[serde(default)]
    pub description: String,
}

/// A grade name: 1–40 ASCII letters, digits, single spaces, `.`, `_`, `-` or `+`, starting and
/// ending with a letter or digit (so it reads the same in a URL, a list and an audit entry:
/// no `..`, no look-alike letters, no runs of spaces a browser would collapse).
pub fn check_name(name: &str) -> Result<(), ApiError> {
    let n = name.len();
    let ok_chars = name.chars().all(|c| c.is_ascii_alphanumeric() || " ._-+".contains(c));
    let ends = |c: Option<char>| c.is_some_and(|c| c.is_ascii_alphanumeric());
    if n == 0
        || n > NAME_MAX
        || !ok_chars
        || !ends(name.chars().next())
        || !ends(name.chars().last())
        || name.contains("  ")
    {
        return Err(ApiError::invalid(
            "name",
            format!(
                "1–{NAME_MAX} ASCII letters, digits, single spaces, '.', '_', '-' or '+', beginning and ending with a letter or digit"
            ),
        ));
    }
    Ok(())
}

/// The loop's own setpoint check ([`crate::control::cascade::LoopConfig::check_setpoint`]), the
/// error naming the grade's `field`.
fn within(field: &str, v: f64, lp: &crate::control::cascade::LoopConfig) -> Result<(), ApiError> {
    lp.check_setpoint(v).map_err(|e| match e {
        crate::control::ControlError::Invalid { message, .. } => ApiError::invalid(field, message),
        other => ApiError::invalid(field, other.to_string()),
    })
}

/// Validates a body against the loops' limits; the grade as it would be stored.
fn grade_from(ctx: &ApiContext, name: &str, b: GradeBody, by: &str) -> Result<queries::GradeRow, ApiError> {
    check_name(name)?;
    let c = &ctx.cfg.cascade;
    within("thin_um", b.thin_um, &c.outer)?;
    let s = c.outer.scaling;
    let thick_um = match b.thick_um {
        Some(v) => v,
        None => {
            let v = (b.thin_um * s.out_nominal / s.pv_nominal * 10.0).round() / 10.0;
            if c.inner.check_setpoint(v).is_err() {
                return Err(ApiError::invalid(
                    "thick_um",
                    format!(
                        "not given, and thin × nominal stretch = {v} is outside the inner loop's setpoint limits [{}, {}]; give it",
                        c.inner.sp_min, c.inner.sp_max
                    ),
                ));
            }
            v
        }
    };
    within("thick_um", thick_um, &c.inner)?;
    // In the closed cascade the thick-sheet setpoint is the outer loop's output: a grade whose
    // thick sheet lies outside its limits could be made only with the cascade open.
    if !(c.outer.out_min..=c.outer.out_max).contains(&thick_um) {
        let given = if b.thick_um.is_some() { String::new() } else { " (thin × nominal stretch; not given)".into() };
        return Err(ApiError::invalid(
            "thick_um",
            format!(
                "{thick_um}{given} is outside the outer loop's output limits [{}, {}], the thick-sheet setpoints the cascade can ask for",
                c.outer.out_min, c.outer.out_max
            ),
        ));
    }
    if let Some(r) = b.ramp_per_min
        && (!r.is_finite() || r <= 0.0)
    {
        return Err(ApiError::invalid("ramp_per_min", "must be finite and > 0 (leave it out for a step)"));
    }
    if b.description.chars().count() > DESCRIPTION_MAX {
        return Err(ApiError::invalid("description", format!("at most {DESCRIPTION_MAX} characters")));
    }
    // One line in the grade table and the audit trail.
    if b.description.chars().any(crate::history::breaks_a_line) {
        return Err(ApiError::invalid("description", "one line, no control characters"));
    }
    Ok(queries::GradeRow {
        name: name.to_string(),
        thin_um: b.thin_um,
        thick_um,
        ramp_um_per_min: b.ramp_per_min,
        description: b.description,
        updated_by: by.to_string(),
        updated_ms: ctx.runtime.snapshot.borrow().t_ms,
    })
}

/// The request the control task gets for a stored grade.
fn request(g: &queries::GradeRow, modes: Option<crate::control::modes::ModeState>) -> GradeRequest {
    GradeRequest {
        name: g.name.clone(),
        thin_um: g.thin_um,
        thick_um: g.thick_um,
        ramp_per_min: g.ramp_um_per_min,
        modes,
    }
}

fn text(g: &queries::GradeRow) -> String {
    let desc = if g.description.is_empty() { String::new() } else { format!(" ({:?})", g.description) };
    format!("{}{desc}", request(g, None).setpoints_text())
}

/// An engineer's change to the grade list, in the audit trail with old → new.
fn audit(ctx: &ApiContext, user: &str, action: &str, old: String, new: String, message: String) {
    let e = super::auth::change_record(ctx, "operator", user, action, old, new, message);
    let _ = ctx.runtime.live.send(crate::runtime::task::Broadcast::Event(std::sync::Arc::new(e.clone())));
    super::auth::send_audit(ctx, e);
}

/// `GET /api/v1/grades`: every grade, by name.
pub async fn list(State(ctx): State<ApiContext>, _u: User) -> Result<Response, ApiError> {
    let rows = queries::grades(&ctx.db).await.map_err(ApiError::history)?;
    Ok(Json(rows.into_iter().map(GradeDto::from).collect::<Vec<_>>()).into_response())
}

/// `PUT /api/v1/grades/{name}` (engineer): creates (201) or replaces (200) a grade.
pub async fn put(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    Path(name): Path<String>,
    body: ApiJson<GradeBody>,
) -> Result<Response, ApiError> {
    let g = grade_from(&ctx, &name, body.0, &user.name)?;
    // The change is audited after it is stored: refused while the audit row could not be queued.
    super::history::historian_has_room(&ctx)?;
    let old = queries::put_grade(&ctx.db, &g).await.map_err(ApiError::history)?;
    let (status, was) = match &old {
        Some(o) => (StatusCode::OK, text(o)),
        None => (StatusCode::CREATED, "none".to_string()),
    };
    let now = text(&g);
    audit(
        &ctx,
        &user.name,
        &format!("grade.{name}"),
        was.clone(),
        now.clone(),
        format!("{} saved grade {name}: {was} → {now}", user.name),
    );
    Ok((status, Json(GradeDto::from(g))).into_response())
}

/// `DELETE /api/v1/grades/{name}` (engineer).
pub async fn delete(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    Path(name): Path<String>,
) -> Result<Response, ApiError> {
    super::history::historian_has_room(&ctx)?;
    match queries::delete_grade(&ctx.db, &name).await.map_err(ApiError::history)? {
        Some(old) => {
            let was = text(&old);
            let message = format!("{} deleted grade {name} ({was})", user.name);
            audit(&ctx, &user.name, &format!("grade.{name}"), was, "deleted".into(), message);
            Ok(StatusCode::NO_CONTENT.into_response())
        }
        None => Err(ApiError::not_found("name", format!("no grade named {name}"))),
    }
}

/// `POST /api/v1/grades/{name}/apply` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApplyBody {
    /// The grade's values as the operator confirmed them: refused (409, `changed`) if the grade
    /// stored now differs, so what was confirmed is what is applied. Absent: as stored now.
    #[serde(default)]
    pub confirmed: Option<Confirmed>,
}

/// `confirmed` of [`ApplyBody`].
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Confirmed {
    /// Thin-film setpoint (µm).
    pub thin_um: f64,
    /// Thick-sheet setpoint (µm).
    pub thick_um: f64,
    /// Ramp rate (µm/min); absent or `null`: at once.
    #[serde(default)]
    pub ramp_per_min: Option<f64>,
    /// The loops' modes, `{"outer","inner"}`, as the operator saw them (what the grade does
    /// depends on them); absent: whatever they are at the apply.
    #[serde(default)]
    pub modes: Option<ConfirmedModes>,
}

/// `confirmed.modes` of [`ApplyBody`]: a pair the loops can be in.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfirmedModes {
    /// `MAN` or `AUTO`.
    pub outer: crate::control::modes::Mode,
    /// `MAN`, `AUTO` or `CAS`.
    pub inner: crate::control::modes::Mode,
}

impl ConfirmedModes {
    /// The pair as the control core has it, refused naming the field when no loops could be in
    /// it (what was seen cannot be that).
    fn checked(&self) -> Result<crate::control::modes::ModeState, ApiError> {
        use crate::control::modes::{Mode, ModeState};
        match (self.outer, self.inner) {
            (Mode::Cas, _) => Err(ApiError::invalid("confirmed.modes.outer", "the outer loop is MAN or AUTO")),
            (Mode::Auto, inner) if inner != Mode::Cas => {
                Err(ApiError::invalid("confirmed.modes.outer", "outer AUTO is only with the inner loop in CAS"))
            }
            (outer, inner) => Ok(ModeState { outer, inner }),
        }
    }
}

/// `POST /api/v1/grades/{name}/apply` (operator): puts the grade's setpoints into force
/// ([`GradeRequest`]); answers with the status.
pub async fn apply(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    Path(name): Path<String>,
    body: ApiJson<ApplyBody>,
) -> Result<Response, ApiError> {
    let modes = body.0.confirmed.as_ref().and_then(|c| c.modes.as_ref()).map(ConfirmedModes::checked).transpose()?;
    // The report's grade runs are made of the grade events this queues: refused while the
    // historian could not take them (a lost one would mislabel or drop a run).
    super::history::historian_has_room(&ctx)?;
    let Some(g) = queries::grade(&ctx.db, &name).await.map_err(ApiError::history)? else {
        return Err(ApiError::not_found("name", format!("no grade named {name}")));
    };
    if let Some(c) = &body.0.confirmed {
        let differs = if c.thin_um != g.thin_um {
            Some("confirmed.thin_um")
        } else if c.thick_um != g.thick_um {
            Some("confirmed.thick_um")
        } else if c.ramp_per_min != g.ramp_um_per_min {
            Some("confirmed.ramp_per_min")
        } else {
            None
        };
        if let Some(field) = differs {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "changed",
                format!(
                    "grade {name} is now {} (saved by {} at {}); check it and apply again",
                    text(&g),
                    g.updated_by,
                    super::rfc3339(g.updated_ms)
                ),
            )
            .with_field(field));
        }
    }
    let req = request(&g, modes);
    let s = ctx.runtime.request(&user.name, Request::Grade(req)).await?;
    Ok(super::loops::status_of(&s))
}

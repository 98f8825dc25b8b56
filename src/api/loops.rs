//! Status, loops (mode, setpoint, output, tuning, model, identification), design preview,
//! alarms and simulator disturbances.

use super::auth::{Engineer, Operator, Reader, User};
use super::error::ApiError;
use super::{ApiContext, ApiJson};
use crate::control::cascade::ModelSpec;
use crate::control::design::{DesignReport, check_pi, design as gpc_design, pi_design};
use crate::control::modes::{LoopId, Mode};
use crate::control::operating::{Coverage, OperatingPoint, Span, coverage};
use crate::control::pid::PiTuning;
use crate::control::robust::Guideline;
use crate::control::{Carima, Constraints, GpcTuning};
use crate::plant::disturbance::Disturbances;
use crate::runtime::excitation::ExcitationRequest;
use crate::runtime::margins::Uncovered;
use crate::runtime::task::{LoopSnapshot, ModelSnapshot, Request, Snapshot, TuningRequest};
use axum::Json;
use axum::extract::{FromRequestParts, Path, State};
use axum::http::StatusCode;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The loop a path names (404 naming `loop` otherwise).
pub(super) fn loop_id(name: &str) -> Result<LoopId, ApiError> {
    match name {
        "outer" => Ok(LoopId::Outer),
        "inner" => Ok(LoopId::Inner),
        _ => Err(ApiError::not_found("loop", format!("no loop `{name}` (outer | inner)"))),
    }
}

/// The loop a path's `{loop}` names, taken with the path, before the body is read: a request to
/// a loop that does not exist is 404 `loop` whatever its body says.
#[derive(Debug, Clone, Copy)]
pub struct LoopPath(pub LoopId);

impl<S: Send + Sync> FromRequestParts<S> for LoopPath {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        // A path that does not decode (not UTF-8) is the path's fault, as on every route.
        let Path(name) = Path::<String>::from_request_parts(parts, state).await.map_err(ApiError::from)?;
        loop_id(&name).map(LoopPath)
    }
}

fn snapshot(ctx: &ApiContext) -> Arc<Snapshot> {
    ctx.runtime.snapshot.borrow().clone()
}

/// `GET /status` body.
#[derive(Debug, Serialize)]
pub struct StatusDto<'a> {
    /// Line time (RFC 3339).
    pub time: String,
    /// Line time (ms since the Unix epoch).
    pub t_ms: i64,
    /// Control ticks since start.
    pub tick: u64,
    /// Line time per real time.
    pub speedup: f64,
    /// `gpc` or `pi`.
    pub algorithm: crate::control::cascade::Algorithm,
    /// Line and drive.
    pub line: &'a crate::runtime::task::LineSnapshot,
    /// Both loops.
    pub loops: LoopsDto<'a>,
    /// Alarms not in the normal state.
    pub alarms: &'a [crate::runtime::alarms::Alarm],
    /// Shelved alarms.
    pub shelved: &'a [crate::runtime::alarms::Shelved],
    /// Commissioning progress.
    pub commissioning: &'a crate::runtime::task::Commissioning,
    /// Simulator disturbances (simulated line only).
    pub disturbances: &'a Option<Disturbances>,
    /// The identification experiment running, if any.
    pub excitation: Option<crate::runtime::excitation::ExcitationStatus>,
    /// The product grade in force (the last applied, until a setpoint is set by hand).
    pub grade: &'a Option<crate::runtime::task::AppliedGrade>,
    /// Control-loop timing.
    pub timing: crate::runtime::task::Timing,
    /// Units of the values.
    pub units: Units,
}

/// `loops` of the status.
#[derive(Debug, Serialize)]
pub struct LoopsDto<'a> {
    /// Thin film → thick-sheet setpoint.
    pub outer: &'a LoopSnapshot,
    /// Thick sheet → drum speed.
    pub inner: &'a LoopSnapshot,
}

/// Units of the status values.
#[derive(Debug, Serialize)]
pub struct Units {
    /// Thicknesses.
    pub thickness: &'static str,
    /// Speeds.
    pub speed: &'static str,
}

const UNITS: Units = Units { thickness: "µm", speed: "m/min" };

/// `GET /api/v1/status`.
pub async fn status(State(ctx): State<ApiContext>, _r: Reader) -> Response {
    status_of(&snapshot(&ctx))
}

pub(crate) fn status_of(s: &Snapshot) -> Response {
    let dto = StatusDto {
        time: super::rfc3339(s.t_ms),
        t_ms: s.t_ms,
        tick: s.tick,
        speedup: s.speedup,
        algorithm: s.algorithm,
        line: &s.line,
        loops: LoopsDto { outer: &s.outer, inner: &s.inner },
        alarms: &s.alarms,
        shelved: &s.shelved,
        commissioning: &s.commissioning,
        disturbances: &s.disturbances,
        excitation: s.excitation,
        grade: &s.grade,
        timing: s.timing,
        units: UNITS,
    };
    Json(dto).into_response()
}

fn pick(s: &Snapshot, id: LoopId) -> &LoopSnapshot {
    match id {
        LoopId::Outer => &s.outer,
        LoopId::Inner => &s.inner,
    }
}

/// `GET /api/v1/loops/{loop}`.
pub async fn get_loop(State(ctx): State<ApiContext>, _r: Reader, LoopPath(id): LoopPath) -> Result<Response, ApiError> {
    let s = snapshot(&ctx);
    Ok(Json(pick(&s, id)).into_response())
}

/// `{"mode": "MAN" | "AUTO" | "CAS"}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeBody {
    /// Mode.
    pub mode: Mode,
}

/// `{"value": …}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueBody {
    /// Value (µm or m/min).
    pub value: f64,
}

async fn ask(ctx: &ApiContext, user: &User, id: LoopId, req: Request) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, req).await?;
    Ok(Json(pick(&s, id)).into_response())
}

/// `PUT /api/v1/loops/{loop}/mode`.
pub async fn put_mode(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    LoopPath(id): LoopPath,
    body: ApiJson<ModeBody>,
) -> Result<Response, ApiError> {
    ask(&ctx, &user, id, Request::Mode(id, body.0.mode)).await
}

/// `PUT /api/v1/loops/{loop}/setpoint` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetpointBody {
    /// The setpoint (µm).
    pub value: f64,
    /// Go there at this rate (µm per minute) instead of at once.
    #[serde(default)]
    pub ramp_per_min: Option<f64>,
}

/// `PUT /api/v1/loops/{loop}/setpoint`.
pub async fn put_setpoint(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    LoopPath(id): LoopPath,
    body: ApiJson<SetpointBody>,
) -> Result<Response, ApiError> {
    let b = body.0;
    ask(&ctx, &user, id, Request::Setpoint(id, b.value, b.ramp_per_min)).await
}

/// `PUT /api/v1/loops/{loop}/output`.
pub async fn put_output(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    LoopPath(id): LoopPath,
    body: ApiJson<ValueBody>,
) -> Result<Response, ApiError> {
    ask(&ctx, &user, id, Request::Output(id, body.0.value)).await
}

/// Tuning as the API shows and takes it.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TuningDto {
    /// N1.
    #[serde(default)]
    pub n1: Option<usize>,
    /// N2.
    #[serde(default)]
    pub n2: Option<usize>,
    /// Nu.
    #[serde(default)]
    pub nu: Option<usize>,
    /// λ.
    #[serde(default)]
    pub lambda: Option<f64>,
    /// Lowest output.
    #[serde(default)]
    pub out_min: Option<f64>,
    /// Highest output.
    #[serde(default)]
    pub out_max: Option<f64>,
    /// Largest output change per sample.
    #[serde(default)]
    pub out_rate_max: Option<f64>,
}

fn tuning_of(l: &LoopSnapshot) -> TuningDto {
    TuningDto {
        n1: Some(l.tuning.n1),
        n2: Some(l.tuning.n2),
        nu: Some(l.tuning.nu),
        lambda: Some(l.tuning.lambda),
        out_min: Some(l.out_min),
        out_max: Some(l.out_max),
        out_rate_max: Some(l.out_rate_max),
    }
}

/// `GET /api/v1/loops/{loop}/tuning`.
pub async fn get_tuning(
    State(ctx): State<ApiContext>,
    _r: Reader,
    LoopPath(id): LoopPath,
) -> Result<Response, ApiError> {
    let s = snapshot(&ctx);
    Ok(Json(tuning_of(pick(&s, id))).into_response())
}

/// `{"algorithm": "gpc" | "pi"}`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlgorithmBody {
    /// The algorithm for both loops.
    pub algorithm: crate::control::cascade::Algorithm,
}

/// `PUT /api/v1/algorithm`: both loops on GPC or on the PI backup, bumplessly; answers with the
/// status after the switch (the PI tunings it derived are in each loop's `pi`).
pub async fn put_algorithm(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    body: ApiJson<AlgorithmBody>,
) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, Request::Algorithm(body.0.algorithm)).await?;
    Ok(status_of(&s))
}

/// `POST /api/v1/loops/{loop}/excitation` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExcitationBody {
    /// Amplitude (± % of the setpoint now).
    pub amplitude_pct: f64,
    /// Length (s of line time).
    pub duration_s: f64,
    /// Shortest time at one level (s); default three inner or two outer samples.
    #[serde(default)]
    pub min_hold_s: Option<f64>,
}

/// `POST /api/v1/loops/{loop}/excitation`: starts a PRBS on the loop's setpoint (loop in AUTO);
/// answers 201 with the experiment.
pub async fn post_excitation(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    LoopPath(id): LoopPath,
    body: ApiJson<ExcitationBody>,
) -> Result<Response, ApiError> {
    let b = body.0;
    let req = ExcitationRequest { amplitude_pct: b.amplitude_pct, duration_s: b.duration_s, min_hold_s: b.min_hold_s };
    let s = ctx.runtime.request(&user.name, Request::Excite(id, req)).await?;
    Ok((StatusCode::CREATED, Json(s.excitation)).into_response())
}

/// `DELETE /api/v1/loops/{loop}/excitation`: stops it; answers with the loop (setpoint restored).
pub async fn delete_excitation(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    LoopPath(id): LoopPath,
) -> Result<Response, ApiError> {
    ask(&ctx, &user, id, Request::StopExcitation(id)).await
}

/// `PUT /api/v1/loops/{loop}/tuning`: absent fields keep their value.
pub async fn put_tuning(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    LoopPath(id): LoopPath,
    body: ApiJson<TuningDto>,
) -> Result<Response, ApiError> {
    let b = body.0;
    let req = TuningRequest {
        n1: b.n1,
        n2: b.n2,
        nu: b.nu,
        lambda: b.lambda,
        out_min: b.out_min,
        out_max: b.out_max,
        out_rate_max: b.out_rate_max,
    };
    let s = ctx.runtime.request(&user.name, Request::Tuning(id, req)).await?;
    Ok(Json(tuning_of(pick(&s, id))).into_response())
}

/// `GET /api/v1/loops/{loop}/model`.
pub async fn get_model(
    State(ctx): State<ApiContext>,
    _r: Reader,
    LoopPath(id): LoopPath,
) -> Result<Response, ApiError> {
    model_json(&pick(&snapshot(&ctx), id).model)
}

/// A loop's model as `GET …/model` answers it (with `last_update` in RFC 3339).
fn model_json(m: &ModelSnapshot) -> Result<Response, ApiError> {
    let mut v = serde_json::to_value(m).map_err(ApiError::internal)?;
    if let Some(t) = m.last_update_ms {
        v["last_update"] = serde_json::Value::String(super::rfc3339(t));
    }
    Ok(Json(v).into_response())
}

/// `PUT /api/v1/loops/{loop}/model` body: a model in the units `GET …/model` shows (percent of
/// the loop's nominal point), so the `a`, `b`, `delay` of a model read earlier can be put back.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelBody {
    /// `[1, a1 … a_na]`.
    pub a: Vec<f64>,
    /// `[b0 … b_{nb−1}]`.
    pub b: Vec<f64>,
    /// Dead time in loop samples; absent: the loop's.
    #[serde(default)]
    pub delay: Option<usize>,
}

/// `PUT /api/v1/loops/{loop}/model`: the loop's GPC (and identifier) take the given model.
pub async fn put_model(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    LoopPath(id): LoopPath,
    body: ApiJson<ModelBody>,
) -> Result<Response, ApiError> {
    let b = body.0;
    let delay = b.delay.unwrap_or_else(|| pick(&snapshot(&ctx), id).model.delay);
    let spec = ModelSpec { a: b.a, b: b.b, delay };
    let s = ctx.runtime.request(&user.name, Request::LoadModel(id, spec)).await?;
    model_json(&pick(&s, id).model)
}

/// `PUT /api/v1/loops/{loop}/identification` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentBody {
    /// Run (true) or freeze (false).
    #[serde(default)]
    pub enabled: Option<bool>,
    /// New `β_min` in (0, 1].
    #[serde(default)]
    pub beta_min: Option<f64>,
    /// Reset the covariance.
    #[serde(default)]
    pub reset: bool,
}

/// `PUT /api/v1/loops/{loop}/identification`.
pub async fn put_identification(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    LoopPath(id): LoopPath,
    body: ApiJson<IdentBody>,
) -> Result<Response, ApiError> {
    let b = body.0;
    let s = ctx
        .runtime
        .request(
            &user.name,
            Request::Identification { lp: id, enabled: b.enabled, beta_min: b.beta_min, reset: b.reset },
        )
        .await?;
    model_json(&pick(&s, id).model)
}

/// `POST /api/v1/design` body: the `filmline design` arguments.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DesignBody {
    /// `[1, a1, …]`.
    pub a: Vec<f64>,
    /// `[b0, …]`.
    pub b: Vec<f64>,
    /// Dead time.
    #[serde(default = "one")]
    pub delay: usize,
    /// T filter.
    #[serde(default)]
    pub t: Option<Vec<f64>>,
    /// N1.
    #[serde(default = "one")]
    pub n1: usize,
    /// N2.
    pub n2: usize,
    /// Nu.
    #[serde(default = "one")]
    pub nu: usize,
    /// λ.
    pub lambda: f64,
    /// α.
    #[serde(default)]
    pub alpha: f64,
    /// Closed-loop samples.
    #[serde(default = "thirty")]
    pub samples: usize,
    /// Input bounds.
    #[serde(default)]
    pub u_min: Option<f64>,
    /// Input bounds.
    #[serde(default)]
    pub u_max: Option<f64>,
    /// Move bound.
    #[serde(default)]
    pub du_max: Option<f64>,
    /// A PI on the same model to compare (the loop's backup): its margins as `pi`.
    #[serde(default)]
    pub pi: Option<PiBody>,
    /// The inner loop's points and limits: the thick-sheet range this GPC covers there, as
    /// `coverage` (or why none, `no_coverage`).
    #[serde(default)]
    pub coverage: Option<CoverageBody>,
}

/// `POST /api/v1/design` `coverage`: where the inner loop runs and the limits of its range, as
/// `loops.inner.margins.operating` and the loop's limits give them.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoverageBody {
    /// The point now.
    pub at: PointBody,
    /// The point the model stands for.
    pub model_at: PointBody,
    /// Cast drum → gauge 1 (m).
    pub transport_m: f64,
    /// The loop's sample (s).
    pub sample_s: f64,
    /// The setpoint limits (µm), lower first.
    pub thick_um: [f64; 2],
    /// The drum's speed limits (m/min), lower first.
    pub speed_m_per_min: [f64; 2],
}

/// A thick-sheet thickness and the drum speed it is cast at.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointBody {
    /// µm.
    pub thick_um: f64,
    /// m/min.
    pub speed_m_per_min: f64,
}

impl CoverageBody {
    /// The points and span, each field checked by name (`coverage.at.thick_um`, …).
    fn checked(&self) -> Result<(OperatingPoint, OperatingPoint, Span), ApiError> {
        let positive = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(ApiError::invalid(&format!("coverage.{field}"), format!("must be a positive number, not {v}")))
            }
        };
        let point = |name: &str, p: PointBody| -> Result<OperatingPoint, ApiError> {
            Ok(OperatingPoint {
                thick_um: positive(&format!("{name}.thick_um"), p.thick_um)?,
                speed_m_per_min: positive(&format!("{name}.speed_m_per_min"), p.speed_m_per_min)?,
            })
        };
        let range = |name: &str, r: [f64; 2]| -> Result<[f64; 2], ApiError> {
            let (lo, hi) = (positive(name, r[0])?, positive(name, r[1])?);
            if lo > hi {
                return Err(ApiError::invalid(&format!("coverage.{name}"), format!("[{lo}, {hi}]: the lower first")));
            }
            Ok([lo, hi])
        };
        if !(self.transport_m > 0.0 && self.transport_m <= 10_000.0) {
            return Err(ApiError::invalid("coverage.transport_m", "must be within (0, 10000] m"));
        }
        let span = Span {
            transport_m: self.transport_m,
            sample_s: positive("sample_s", self.sample_s)?,
            thick_um: range("thick_um", self.thick_um)?,
            speed_m_per_min: range("speed_m_per_min", self.speed_m_per_min)?,
        };
        Ok((point("at", self.at)?, point("model_at", self.model_at)?, span))
    }
}

/// `POST /api/v1/design` answer: the design, and the inner loop's coverage when asked for.
#[derive(Debug, Serialize)]
pub struct DesignAnswer {
    /// The GPC's design and the PI's margins.
    #[serde(flatten)]
    pub report: DesignReport,
    /// The thick-sheet range the GPC covers, when `coverage` was asked for and there is one.
    pub coverage: Option<Coverage>,
    /// Why there is none, when it was asked for.
    pub no_coverage: Option<Uncovered>,
}

/// `POST /api/v1/design` `pi`: a PI in the model's units and its sample time.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PiBody {
    /// Proportional gain (sign included).
    pub kc: f64,
    /// Integral time (s).
    pub ti_s: f64,
    /// Sample time (s).
    pub period_s: f64,
}

fn one() -> usize {
    1
}
fn thirty() -> usize {
    30
}

/// `POST /api/v1/design`.
pub async fn design(State(ctx): State<ApiContext>, _u: User, body: ApiJson<DesignBody>) -> Result<Response, ApiError> {
    let b = body.0;
    if b.samples > 1000 {
        return Err(ApiError::invalid("samples", "at most 1000"));
    }
    let ctl = |e: crate::control::ControlError| {
        let field = e.field().unwrap_or("body").to_string();
        let msg = match e {
            crate::control::ControlError::Invalid { message, .. } => message,
            other => other.to_string(),
        };
        ApiError::invalid(&field, msg)
    };
    let mut model = Carima::new(&b.a, &b.b, b.delay).map_err(ctl)?;
    if let Some(t) = &b.t {
        model = model.with_t_filter(t).map_err(ctl)?;
    }
    let tuning = GpcTuning { n1: b.n1, n2: b.n2, nu: b.nu, lambda: b.lambda, alpha: b.alpha };
    let c = Constraints {
        u_min: b.u_min.unwrap_or(f64::NEG_INFINITY),
        u_max: b.u_max.unwrap_or(f64::INFINITY),
        du_max: b.du_max.unwrap_or(f64::INFINITY),
    };
    // A bad PI is refused before the request waits its turn.
    let pi_err = |e: crate::control::ControlError| match e {
        crate::control::ControlError::Invalid { field, message } => ApiError::invalid(&format!("pi.{field}"), message),
        other => ctl(other),
    };
    let pi = match b.pi {
        Some(p) => {
            let t = PiTuning { kc: p.kc, ti_s: p.ti_s };
            check_pi(&t, p.period_s).map_err(pi_err)?;
            Some((t, p.period_s))
        }
        None => None,
    };
    // About a quarter of a second for the largest request (BENCHMARKS.md, the dead-time
    // margin's eigenvalues): off the runtime's workers, which the control task shares, and one
    // at a time.
    // The turn goes with the computation: it is not given back early by a client going away.
    let wanted = b.coverage.as_ref().map(CoverageBody::checked).transpose()?;
    let turn = design_turn(ctx.design_turn.clone(), DESIGN_WAIT).await?;
    let (gpc, pi, covered) = tokio::task::spawn_blocking(move || {
        let _turn = turn;
        let pi = pi.map(|(t, period_s)| pi_design(&model, t, period_s));
        let gpc = gpc_design(&model, tuning, c, b.samples);
        let covered = match (&gpc, wanted) {
            (Ok(d), Some((at, model_at, span))) => {
                Some(coverage(&model, &d.controller, Guideline::USUAL, model_at, at, span))
            }
            _ => None,
        };
        (gpc, pi, covered)
    })
    .await
    .map_err(ApiError::internal)?;
    let gpc = gpc.map_err(ctl)?;
    let pi = pi.transpose().map_err(pi_err)?;
    let (coverage, no_coverage) = match covered {
        Some(Ok(c)) => (Some(c), None),
        Some(Err(why)) => (None, Some(Uncovered::of(why))),
        None => (None, None),
    };
    Ok(Json(DesignAnswer { report: DesignReport { gpc, pi }, coverage, no_coverage }).into_response())
}

/// The longest a `POST /design` waits for its turn.
const DESIGN_WAIT: std::time::Duration = std::time::Duration::from_secs(5);

/// A turn to compute a `POST /design`: one at a time per server (the computation is
/// CPU-bound, on a blocking thread); a request that waits longer than `wait` for it is
/// answered 503.
pub async fn design_turn(
    turn: Arc<tokio::sync::Semaphore>,
    wait: std::time::Duration,
) -> Result<tokio::sync::OwnedSemaphorePermit, ApiError> {
    tokio::time::timeout(wait, turn.acquire_owned())
        .await
        .map_err(|_| {
            ApiError::new(
                axum::http::StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                "other design previews are being computed; try again",
            )
        })?
        .map_err(ApiError::internal)
}

/// `GET /api/v1/alarms`.
pub async fn alarms(State(ctx): State<ApiContext>, _r: Reader) -> Response {
    let s = snapshot(&ctx);
    Json(&s.alarms).into_response()
}

/// `POST /api/v1/alarms/{id}/ack`.
pub async fn ack_alarm(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, Request::AckAlarm(id)).await?;
    Ok(Json(&s.alarms).into_response())
}

/// `POST /api/v1/alarms/{id}/shelve` body.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShelveBody {
    /// How long (min, at most a shift: 480).
    pub minutes: f64,
    /// Why (for the audit trail and whoever comes next).
    pub reason: String,
}

/// The alarm table after a shelving change.
#[derive(Debug, Serialize)]
pub struct AlarmsDto<'a> {
    /// Alarms not in the normal state.
    pub alarms: &'a [crate::runtime::alarms::Alarm],
    /// Shelved alarms.
    pub shelved: &'a [crate::runtime::alarms::Shelved],
}

/// `POST /api/v1/alarms/{id}/shelve`.
pub async fn shelve_alarm(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    Path(id): Path<String>,
    body: ApiJson<ShelveBody>,
) -> Result<Response, ApiError> {
    let b = body.0;
    let s = ctx.runtime.request(&user.name, Request::Shelve { id, minutes: b.minutes, reason: b.reason }).await?;
    Ok(Json(AlarmsDto { alarms: &s.alarms, shelved: &s.shelved }).into_response())
}

/// `POST /api/v1/alarms/{id}/unshelve`.
pub async fn unshelve_alarm(
    State(ctx): State<ApiContext>,
    Operator(user): Operator,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, Request::Unshelve(id)).await?;
    Ok(Json(AlarmsDto { alarms: &s.alarms, shelved: &s.shelved }).into_response())
}

/// `GET /api/v1/sim/disturbances`.
pub async fn get_disturbances(State(ctx): State<ApiContext>, _e: Engineer) -> Result<Response, ApiError> {
    let s = snapshot(&ctx);
    match &s.disturbances {
        Some(d) => Ok(Json(d).into_response()),
        None => Err(ApiError::new(StatusCode::CONFLICT, "not_simulated", "the line is not simulated")),
    }
}

/// `PUT /api/v1/sim/disturbances`: the complete setting (absent keys: none).
pub async fn put_disturbances(
    State(ctx): State<ApiContext>,
    Engineer(user): Engineer,
    body: ApiJson<Disturbances>,
) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, Request::Disturbances(body.0)).await?;
    Ok(Json(&s.disturbances).into_response())
}

/// `GET /api/v1/profile`: the latest CD profile of each gauge.
pub async fn profile(State(ctx): State<ApiContext>, _r: Reader) -> Response {
    let p = ctx.runtime.profiles.lock().map(|p| p.clone()).unwrap_or_default();
    Json(serde_json::json!({"thick": p[0], "thin": p[1]})).into_response()
}

/// `POST /api/v1/line/drive-reset`: an `Enable` edge to a tripped drive (operator, audited).
pub async fn drive_reset(State(ctx): State<ApiContext>, Operator(user): Operator) -> Result<Response, ApiError> {
    let s = ctx.runtime.request(&user.name, Request::DriveReset).await?;
    Ok(Json(&s.line).into_response())
}

#[cfg(test)]
mod tests {
    use super::design_turn;
    use std::sync::Arc;
    use std::time::Duration;

    #[tokio::test(start_paused = true)]
    async fn a_design_that_waits_too_long_for_its_turn_is_answered_503_and_the_next_gets_it() {
        let turn = Arc::new(tokio::sync::Semaphore::new(1));
        let wait = Duration::from_secs(5);
        let held = design_turn(turn.clone(), wait).await.expect("the first takes the turn at once");
        let t0 = tokio::time::Instant::now();
        let refused = design_turn(turn.clone(), wait).await.expect_err("the turn is held");
        assert_eq!(refused.status, axum::http::StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(refused.code, "unavailable");
        assert_eq!(t0.elapsed(), wait, "it waited its whole time");
        // One that is waiting when the turn is given back gets it then.
        let waiting = tokio::spawn(design_turn(turn.clone(), wait));
        tokio::time::sleep(Duration::from_secs(2)).await;
        drop(held);
        assert!(waiting.await.expect("no panic").is_ok());
        // Another server's turn is its own.
        let other = Arc::new(tokio::sync::Semaphore::new(1));
        let _busy = turn.clone().acquire_owned().await.expect("open");
        assert!(design_turn(other, wait).await.is_ok());
    }
}

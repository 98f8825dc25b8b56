// filmline dashboard: plain JavaScript on the REST + WebSocket API, uPlot for trends.
// The server enforces every rule; the page hides what a role may not do and never sends
// anything typed while the connection is down.
"use strict";

const ROLES = ["viewer", "operator", "engineer", "admin"];
const S = {
  me: null,            // {username, role}
  snap: null,          // last status (REST shape: loops.outer / loops.inner)
  connected: false,    // WebSocket up and a fresh snapshot received
  ws: null,
  backoff: 1000,
  reconnectTimer: null,
  statusTimer: null,
  tab: "overview",
  trend: { windowS: 3600, live: true, from: null, to: null, charts: {}, data: {}, events: [] },
  profiles: { thick: [], thin: [] },
  // Per gauge: a (re)synchronised socket may have missed scans; the next one added says.
  profileResync: { thick: false, thin: false },
  events: [],
  evPage: 300,         // events per page of the event list
  // How many events the list shows: one page, and one more per "Older events".
  evShown: 300,
  evSince: 0,          // where the first page of the event list starts (ms)
  evKind: null,        // the kind the list was loaded for
  evGen: 0,            // bumped by each first-page load: an older page asked before it is dropped
  evOlderBusy: false,  // an older page is on its way
  repToken: 0,         // bumped by each report load: an answer for a period chosen before is dropped
  repAsked: false,     // a report was asked for since the sign-in (the tab shown first loads one then)
  shown: null,         // the user and role the page shows ({username, role}), set by startApp
  signin: 0,           // +1 at every start of the app and every sign-out: an answer asked for before is void
  whoNote: null,       // {text, until}: the header's word on a login in another tab
  epoch: 0,            // +1 on every disconnect: a confirmation opened before one is void
  statusPromise: null, // the status fetch in flight
  statusNext: null,    // the one queued after it
  lastSampleAt: 0,     // performance.now() of the last sample (or snapshot): the freshness watchdog
  lastSampleT: null,   // line time (t_ms) of the newest sample (or snapshot) on this socket
  statusAskedAt: null, // performance.now() of the oldest status fetch not yet answered: the other watchdog
  statusLagMs: 0,      // how far (line ms) the last status was behind the newest sample when it was asked
  busy: new Set(),     // buttons whose request is in flight: they stay disabled, a reconnect too
  acking: new Set(),   // alarms whose acknowledgement is in flight (their rows are redrawn meanwhile)
  modeBusy: new Set(), // loops whose mode change is being asked or sent: their mode buttons stay off
  confirmPending: null, // the confirmation question being asked: {resolve, epoch}
  wsNote: null,        // why the socket is being closed, for the banner
  alarmsKey: "",
  gradesToken: 0,      // bumped by each grade-list request; `gradesShown`: the newest one shown
  gradesShown: 0,
  usersToken: 0,       // bumped by each user-list load: an older answer is not shown over it
  deleting: new Set(), // "grade:<name>" / "user:<name>" whose Delete is in flight
  stepKey: null,       // the inner model the commissioning step response was drawn for
  stepDrawnAt: -Infinity, // performance.now() of its last draw; `stepTimer`: the redraw waiting
  stepTimer: null,
  stepToken: 0,        // bumped by each draw: an older answer is not drawn over a newer one
};

// Any CSP violation shows up as a console error (the browser tests fail on those).
document.addEventListener("securitypolicyviolation", (e) => console.error(`CSP: ${e.violatedDirective} ${e.blockedURI}`));

const $ = (sel) => document.querySelector(sel);
const $$ = (sel) => Array.from(document.querySelectorAll(sel));
const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(d));
const roleAtLeast = (r) => S.me && ROLES.indexOf(S.me.role) >= ROLES.indexOf(r);
/// Every time the dashboard shows is UTC (RFC 3339, as the API's), the trend axes too.
const iso = (ms) => new Date(ms).toISOString();

/// The answer to a request asked before a sign-out or a start afresh (another user now): it
/// belongs to a session that is over, so nothing of it is shown ([`api`] throws this instead).
class Superseded extends Error {
  constructor() { super("asked in a session that has ended"); }
}

class ApiError extends Error {
  constructor(status, body) {
    const e = (body && body.error) || {};
    super(e.message || `HTTP ${status}`);
    this.status = status;
    this.code = e.code;
    this.field = e.field;
  }
}

/// Whether a status has arrived; if not, says so in `msgSel`.
function haveSnap(msgSel) {
  if (!S.snap) $(msgSel).textContent = "no status yet; try again";
  return S.snap !== null;
}

/// An API error with the field it names, as the server said it.
const errorText = (e) => (e.field ? `${e.field}: ${e.message}` : e.message);
/// An answer of an earlier session (see [`Superseded`]): its caller shows nothing.
const voided = (e) => e instanceof Superseded;

/// Shows an error in `msgEl` with the field it names, and marks the input at fault
/// aria-invalid: the one a check in the page refused (`e.input`), or the one `fields` maps the
/// server's field to (API name → input). `clearInvalid` takes the marks off at the next submit.
function showError(msgEl, e, fields = {}) {
  if (voided(e)) return;
  msgEl.textContent = errorText(e);
  const input = e.input || (e.field && Object.hasOwn(fields, e.field) ? fields[e.field] : null);
  if (input) input.setAttribute("aria-invalid", "true");
}

function clearInvalid(fields) {
  for (const el of Object.values(fields)) if (el) el.removeAttribute("aria-invalid");
}

/// An error about one input of the page's own (a blank, not a number).
function inputError(input, message) {
  const e = new Error(message);
  e.input = input;
  return e;
}

/// Runs `fn` (a request) with `btn` disabled, so a second click cannot send it twice; the
/// button comes back after it, unless the connection is down (for those a drop blocks).
async function whileBusy(btn, fn) {
  S.busy.add(btn);
  btn.disabled = true;
  try {
    return await fn();
  } finally {
    S.busy.delete(btn);
    btn.disabled = btn.closest("main") ? !S.connected : false;
  }
}

/// How long a request may take before the page gives up on it (ms): the status is polled every
/// second, and one that does not come within 5 s counts as lost (the watchdog in startApp).
const STATUS_TIMEOUT_MS = 5000;
const API_TIMEOUT_MS = 15000;

async function api(method, path, body, timeoutMs = API_TIMEOUT_MS) {
  // An answer that comes after a sign-out (or a start afresh for another user) is not the
  // next user's: neither its result nor its error reaches the page.
  const signin = S.signin;
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), timeoutMs);
  const opts = { method, credentials: "same-origin", headers: {}, signal: ctl.signal };
  if (body !== undefined) {
    opts.headers["content-type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  let r, text;
  try {
    r = await fetch(path, opts);
    text = await r.text();
  } catch (e) {
    if (S.signin !== signin) throw new Superseded();
    if (!ctl.signal.aborted) throw e;
    // A request that changes something may still have been carried out.
    throw new Error(`no answer from the server within ${timeoutMs / 1000} s` +
      (method === "GET" ? "" : " (it may still have been carried out: check before trying again)"));
  } finally {
    clearTimeout(timer);
  }
  if (S.signin !== signin) throw new Superseded();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch (_) { data = text; }
  if (!r.ok) throw new ApiError(r.status, data);
  return data;
}

// ---------------------------------------------------------------- login

/// Who is logged in, and until when: `ends_ms` is the end on this browser's clock, counted from
/// the seconds the server says are left (a browser whose clock is off still warns on time).
async function fetchMe() {
  const me = await api("GET", "/api/v1/auth/me");
  me.ends_ms = Date.now() + me.expires_in_s * 1000;
  return me;
}

/// Whether a failed `/auth/me` says there is no session (401), rather than that the server
/// could not say (starting, busy, unreachable).
const noSession = (e) => e instanceof ApiError && e.status === 401;

async function boot() {
  try {
    S.me = await fetchMe();
    startApp();
  } catch (e) {
    showLogin();
    // A kiosk whose page loads before the server is up (or while it is busy) would stay at the
    // login though its session is good: asked again until the server answers.
    if (!noSession(e)) askAgainSoon(e);
  }
}

function askAgainSoon(e) {
  const said = `The server could not say whether you are logged in (${e.message}); asking again in 5 s.`;
  // Said once (the line is an alert: not announced again every 5 s).
  if ($("#login-error").textContent !== said) $("#login-error").textContent = said;
  S.bootTimer = setTimeout(bootAgain, 5000);
}

async function bootAgain() {
  S.bootTimer = null;
  if (!$("#app-view").hidden) return;
  try {
    const me = await fetchMe();
    // A login typed meanwhile started the page already.
    if (!$("#app-view").hidden || S.loggingIn) return;
    S.me = me;
    $("#login-error").textContent = "";
    startApp();
  } catch (e) {
    if (e instanceof Superseded || !$("#app-view").hidden || S.loggingIn) return;
    if (noSession(e)) { $("#login-error").textContent = ""; return; }
    askAgainSoon(e);
  }
}

function showLogin() {
  // Nothing of the last user's stays for the next one.
  if ($("#pw-dialog").open) $("#pw-dialog").close();
  $("#users-table tbody").innerHTML = "";
  $("#user-msg").textContent = "";
  S.grades = null;
  $("#grades-table tbody").innerHTML = "";
  $("#grade-select").innerHTML = "";
  $("#grade-msg").textContent = "";
  $("#ov-drive-msg").textContent = "";
  clearIdentified();
  clearReport();
  S.repAsked = false;
  $("#app-view").hidden = true;
  $("#login-view").hidden = false;
  $("#login-user").focus();
}

$("#login-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  // A login typed meanwhile is what counts.
  clearTimeout(S.bootTimer);
  S.bootTimer = null;
  $("#login-error").textContent = "";
  const fields = { username: $("#login-user"), password: $("#login-pass") };
  clearInvalid(fields);
  S.loggingIn = true;
  try {
    await api("POST", "/api/v1/auth/login", { username: $("#login-user").value, password: $("#login-pass").value });
    $("#login-pass").value = "";
    S.me = await fetchMe();
    startApp();
  } catch (e) {
    showError($("#login-error"), e, fields);
  } finally {
    S.loggingIn = false;
  }
});

/// The session is over (a logout, or the server answered 401: a password changed elsewhere, the
/// user replaced or deleted): everything that polls or listens stops, once, and the login shows.
function signedOut() {
  // A session that ran out (`server.session_hours`) says so at the login: not a fault.
  const ended = S.me && S.me.ends_ms <= Date.now() + 5000;
  if (ended) $("#login-error").textContent = `Your session ended at ${iso(Date.parse(S.me.expires_at)).slice(11, 19)} UTC: log in again.`;
  clearInterval(S.sessionTimer);
  S.signin += 1;
  S.me = null;
  S.shown = null;
  S.whoNote = null;
  S.snap = null;
  S.events = [];
  if (S.ws) { S.ws.onclose = null; S.ws.close(); S.ws = null; }
  clearInterval(S.statusTimer);
  clearTimeout(S.reconnectTimer);
  setConnected(false);
  showLogin();
}

/// The last quarter hour of a session is announced in the header (sessions are not extended: a
/// fresh login is), so an operator is not logged out mid-shift unwarned. Counted on the browser's
/// clock from what the server said was left, so a clock that is off does not matter.
async function renderSession() {
  const el = $("#session-warn");
  // Near the end, asked afresh: a login in another tab replaced this tab's session too.
  const me = S.me;
  if (me && !el.hidden && S.connected) {
    try {
      const fresh = await fetchMe();
      if (S.me !== me) return; // signed out (or in) meanwhile
      if (follow(fresh)) return;
    } catch (e) {
      if (e.status === 401 && S.me === me) { signedOut(); return; }
    }
  }
  const left = S.me ? S.me.ends_ms - Date.now() : Infinity;
  const note = S.whoNote && S.whoNote.until > Date.now() ? S.whoNote.text : "";
  el.hidden = !(left <= 15 * 60000) && !note;
  if (left <= 15 * 60000) {
    el.textContent = left > 0
      ? `session ends in ${Math.max(1, Math.ceil(left / 60000))} min: log out and in again to go on`
      : "session ended: log in again";
  } else if (note) {
    el.textContent = note;
  }
}

/// `fresh` (an answer of `/auth/me`) is who the page's requests now act as. A login in another
/// tab replaces this tab's session too (the cookie is shared): a user or role other than the one
/// the page shows is followed (header, role panels) and said in the header for five minutes.
/// Returns whether the page started afresh for it.
function follow(fresh) {
  const shown = S.shown;
  if (!shown) return false; // signed out meanwhile: an answer asked for before is no session
  S.me = fresh;
  if (fresh.username === shown.username && fresh.role === shown.role) return false;
  S.whoNote = {
    text: `now signed in as ${fresh.username} (${fresh.role}): a login in another tab replaced this session`,
    until: Date.now() + 5 * 60000,
  };
  // The last user's event list (an admin's may hold auth events) is not this one's.
  S.events = [];
  startApp();
  return true;
}

/// Every 30 s the page asks who it is, so a login in another tab is followed ([`follow`]) even
/// when no session warning shows.
async function checkWho() {
  const me = S.me;
  if (!me || !S.connected) return;
  let fresh;
  try {
    fresh = await fetchMe();
  } catch (e) {
    if (e.status === 401 && S.me === me) signedOut();
    return;
  }
  // The page's copy of the session is replaced only for another user (`follow`).
  if (S.me === me && S.shown && (fresh.username !== S.shown.username || fresh.role !== S.shown.role)) follow(fresh);
}

$("#logout-btn").addEventListener("click", () => whileBusy($("#logout-btn"), async () => {
  try {
    await api("POST", "/api/v1/auth/logout");
  } catch (e) {
    // Only the server's answer clears the (HttpOnly) cookie: unless the session is gone already
    // (401), it may still be valid, and the login screen would hide a session a reload resumes.
    if (voided(e)) return; // the page started afresh for another user meanwhile
    if (e.status !== 401) {
      S.whoNote = { text: `log out failed (${errorText(e)}): still signed in`, until: Date.now() + 60000 };
      renderSession();
      return;
    }
  }
  signedOut();
}));

function startApp() {
  S.signin += 1;
  S.shown = { username: S.me.username, role: S.me.role };
  $("#login-view").hidden = true;
  $("#app-view").hidden = false;
  $("#who").textContent = `${S.me.username} (${S.me.role})`;
  for (const el of $$("[data-role]")) {
    el.hidden = !roleAtLeast(el.dataset.role);
    // An option hidden is not to be chosen either (some browsers still offer hidden ones).
    if (el.tagName === "OPTION") el.disabled = el.hidden;
  }
  // A choice the last user made that this one may not (the admin's `auth` events kind) goes.
  for (const sel of $$("select")) if (sel.selectedOptions[0] && sel.selectedOptions[0].disabled) sel.value = "";
  // A page the new user may not see (the last user's Users tab) gives way to the overview;
  // one they may is loaded afresh (the last user's lists were cleared at the logout).
  showTab($(`.tab[data-tab=${S.tab}]`).hidden ? "overview" : S.tab);
  setConnected(false);
  connect();
  renderSession();
  clearInterval(S.sessionTimer);
  S.sessionTimer = setInterval(() => { renderSession(); checkWho(); }, 30000);
  clearInterval(S.statusTimer);
  S.statusTimer = setInterval(() => {
    if (!S.connected) return;
    // A connection that stays open but brings nothing (half-open TCP after a network change, a
    // control task that stopped) is lost all the same: no sample for three periods (or 5 s).
    // So is one whose status (the faceplates, modes and alarms) cannot be read: a status asked
    // for and not had within 5 s (failing or hung), or one that was already three periods
    // (or 5 s) behind the samples when it was asked for. Periods and lags in real time.
    const period = S.snap && S.snap.timing ? S.snap.timing.period_s * 1000 : 15000;
    const limit = Math.max(3 * period, 5000);
    const speedup = S.snap && S.snap.speedup > 0 ? S.snap.speedup : 1;
    const now = performance.now();
    const quiet = now - S.lastSampleAt;
    const unread = S.statusAskedAt === null ? 0 : now - S.statusAskedAt;
    const lag = S.statusLagMs / speedup;
    const why = quiet > limit ? `no data from the server for ${Math.round(quiet / 1000)} s`
      : unread > STATUS_TIMEOUT_MS ? `no status from the server for ${Math.round(unread / 1000)} s`
      : lag > limit ? `the status is ${Math.round(lag / 1000)} s behind the live data`
      : null;
    if (why && S.ws) {
      const ws = S.ws;
      S.wsNote = why;
      ws.close();
      if (ws.onclose) ws.onclose();
      return;
    }
    if (!S.statusPromise) refreshStatus();
  }, 1000);
}

// ---------------------------------------------------------------- connection

function setConnected(on, note) {
  if (!on && S.connected) S.epoch++;
  if (!on) {
    // A confirmation opened before the drop is cancelled; nothing typed is kept.
    const d = $("#confirm");
    if (d.open) d.close("cancel");
    settleConfirm(false);
    S.tuningLoaded = false;
    S.modelLoaded = false;
  }
  S.connected = on;
  document.body.classList.toggle("disconnected", !on);
  $("#pw-btn").disabled = !on;
  if (!on && $("#pw-dialog").open) $("#pw-dialog").close();
  const c = $("#conn");
  c.classList.toggle("down", !on);
  c.textContent = on ? "connected" : (note || "disconnected");
  // Every control is blocked while disconnected; value inputs are cleared so no number typed
  // against the state before is sent later. Free text (`data-keep`: a shift-log note, a shelve
  // reason, a grade's or user's name and description) is kept: whatever goes with it is
  // confirmed afresh before it is sent.
  for (const el of $$("main button, main input, main select, #alarm-table button, #alarm-banner button")) {
    // Trends and the report only read (but a note is written).
    if ((el.closest("#tab-trends") && !el.id.startsWith("note-")) || el.closest("#tab-report") || ["ev-kind", "ev-refresh", "tun-loop", "wiz-inner-tune", "wiz-outer-tune"].includes(el.id)) continue;
    // A button whose request is still in flight stays off (an identification over a reconnect);
    // "Put into the form" has nothing to put before an identification answered.
    el.disabled = !on || S.busy.has(el) || (el.id === "mdl-id-use" && !S.identified);
    if (!on && el.tagName === "INPUT" && !el.hasAttribute("data-keep")) { el.value = ""; el.removeAttribute("aria-invalid"); }
  }
  // The alarm rows are drawn afresh (an ack in flight keeps its button off).
  S.alarmsKey = "";
  renderDriveReset();
  if (on) render();
}

function connect() {
  if (S.ws) { S.ws.onclose = null; try { S.ws.close(); } catch (_) {} }
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/api/v1/ws`);
  S.ws = ws;
  // Line time of another server (one restarted) says nothing about this one's status.
  S.lastSampleT = null;
  S.statusLagMs = 0;
  ws.onopen = () => { ws.opened = true; };
  ws.onmessage = (m) => {
    let msg;
    try { msg = JSON.parse(m.data); } catch (_) { return; }
    if (msg.type === "snapshot") {
      // A fresh snapshot before the controls come back, and only if this socket is still the
      // live one. If the status cannot be had, the connection starts over (with back-off)
      // rather than staying half up. A resync on a live socket (it lagged behind the samples)
      // keeps the status it has until the fresh one, so the controls stay usable; a new socket
      // (after a drop, perhaps to a restarted server) starts afresh.
      if (!S.connected) S.snap = null;
      S.profileResync = { thick: true, thin: true };
      S.lastSampleAt = performance.now();
      S.lastSampleT = msg.t_ms;
      refreshStatus().then((ok) => {
        if (S.ws !== ws) return;
        if (!ok) {
          S.wsNote = "the status could not be read";
          ws.close();
          if (ws.onclose) ws.onclose();
          return;
        }
        if (ws.readyState !== WebSocket.OPEN) return;
        setConnected(true);
        loadTrends();
        loadGrades();
        loadEvents(true);
        loadProfiles();
        // The report tab shown at a sign-in asked before any status (and so loaded nothing).
        if (S.tab === "report" && !S.repAsked) loadReport();
      });
    } else if (msg.type === "sample") {
      S.lastSampleAt = performance.now();
      S.lastSampleT = msg.t_ms;
      // The back-off starts again only once data flows (a server whose control task stopped
      // answers the status but sends no sample: its reconnects back off).
      S.backoff = 1000;
      onSample(msg);
    } else if (msg.type === "profile") {
      onProfile(msg);
    } else if (msg.type === "alarm" || msg.type === "event") {
      if (msg.type === "event") {
        // The list holds the kind it is filtered on only, so its cap counts rows it shows.
        const kind = $("#ev-kind").value;
        if (!kind || msg.kind === kind) addLiveEvent(msg);
        onTrendEvent(msg);
        // Someone saved or deleted a grade: the list (and the edited/deleted hint) follows.
        if (typeof msg.action === "string" && msg.action.startsWith("grade.")) loadGrades();
      }
      refreshStatus();
    }
  };
  ws.onclose = () => {
    // Once per socket (a close called here and the browser's close event after it).
    ws.onclose = null;
    if (S.ws !== ws) return;
    S.ws = null;
    const wait = S.backoff;
    S.backoff = Math.min(S.backoff * 2, 10000);
    const why = S.wsNote ? ` (${S.wsNote})` : "";
    S.wsNote = null;
    setConnected(false, `disconnected${why} — reconnecting in ${Math.round(wait / 1000)} s`);
    if (!ws.opened) explainRefusal(wait);
    clearTimeout(S.reconnectTimer);
    S.reconnectTimer = setTimeout(async () => {
      // After a server restart the session may be gone: back to the login.
      // Not the session object (a same-user refresh replaces it): a sign-out or a start since.
      const signin = S.signin;
      try {
        const fresh = await fetchMe();
        if (S.signin !== signin) return; // signed out (or in afresh) while asking
        if (follow(fresh)) return; // started afresh (and connected) for another user
      } catch (e) {
        if (S.signin !== signin) return;
        if (e.status === 401) { signedOut(); return; }
      }
      connect();
    }, wait);
  };
}

/// A socket refused at its upgrade tells the page nothing (the browser sees only a close): the
/// server's reason (every place taken, this user's share held by other tabs) is asked for with a
/// plain request to the same route, which the same checks answer, and shown while waiting.
async function explainRefusal(wait) {
  const signin = S.signin;
  try { await api("GET", "/api/v1/ws"); } catch (e) {
    if (S.signin !== signin || S.connected || S.ws) return;
    if (e instanceof ApiError && (e.status === 503 || e.status === 403)) {
      $("#conn").textContent = `disconnected (${e.message}) — reconnecting in ${Math.round(wait / 1000)} s`;
    }
  }
}

/// A fresh status for a request about to be made: true if read; false if not, said in
/// `msgEl`, unless a sign-out came meanwhile (then nothing is said: it is another user's page).
async function freshStatus(msgEl) {
  const signin = S.signin;
  const ok = (await refreshStatus()) && S.snap !== null;
  if (S.signin !== signin) return false;
  if (!ok) msgEl.textContent = "the status could not be read; try again";
  return ok;
}

/// Fetches the status; resolves to whether it succeeded. The answer is never older than the
/// call: with a fetch in flight (begun before whatever the caller just did) one more follows
/// it, shared by every call made meanwhile. Older answers never replace newer ones.
function refreshStatus() {
  if (S.statusNext) return S.statusNext;
  if (S.statusPromise) {
    S.statusNext = S.statusPromise.then(() => {
      S.statusNext = null;
      return fetchStatus();
    });
    return S.statusNext;
  }
  return fetchStatus();
}

function fetchStatus() {
  // What the status must have caught up with: the newest sample already here (it is sent before
  // the status is published, and samples come by another way, so the two are compared as asked).
  const ws = S.ws, sampleT = S.lastSampleT;
  if (S.statusAskedAt === null) S.statusAskedAt = performance.now();
  const p = (async () => {
    try {
      const s = await api("GET", "/api/v1/status", undefined, STATUS_TIMEOUT_MS);
      S.statusAskedAt = null;
      if (S.ws === ws) S.statusLagMs = sampleT === null ? 0 : Math.max(0, sampleT - s.t_ms);
      if (!S.snap || s.tick >= S.snap.tick || s.t_ms < S.snap.t_ms) S.snap = s;
      render();
      return true;
    } catch (e) {
      if (e.status === 401 && S.me) signedOut();
      return false;
    } finally {
      if (S.statusPromise === p) S.statusPromise = null;
    }
  })();
  S.statusPromise = p;
  return p;
}

// ---------------------------------------------------------------- rendering

function render() {
  const s = S.snap;
  if (!s) return;
  $("#line-time").textContent = iso(s.t_ms);
  $("#algorithm").textContent = s.algorithm.toUpperCase();
  renderOverview(s);
  renderGrade(s);
  renderFaceplate("outer", s);
  renderFaceplate("inner", s);
  renderAlarms(s);
  renderWizard(s);
  renderAlgorithm(s);
  renderModelNow(s);
  if (!S.tuningLoaded) loadTuningForm();
}

function qClass(q) {
  return q === "stale" ? "q-stale" : q === "bad" ? "q-bad" : "";
}

function renderOverview(s) {
  const l = s.line, o = s.loops.outer, i = s.loops.inner;
  $("#ov-speed").textContent = fmt(l.speed_m_per_min, 2);
  $("#ov-applied").textContent = fmt(l.applied_m_per_min, 2);
  // No status taken in yet (the first control tick is still to come): not known, not an alarm.
  const unheard = !l.ready && !l.silent && l.speed_m_per_min === null;
  $("#ov-drive").textContent = l.ready ? "drive ready" : unheard ? "drive: no status yet"
    : `drive NOT READY${l.silent ? " (silent: no status)" : l.fault ? " (fault " + l.fault + ")" : ""}`;
  $("#ov-drive").className = l.ready || unheard ? "muted live" : "alarm sev-high live";
  renderDriveReset();
  const thick = $("#ov-thick"); thick.textContent = fmt(i.pv, 1); thick.className = qClass(i.pv_quality);
  const thin = $("#ov-thin"); thin.textContent = fmt(o.pv, 2); thin.className = qClass(o.pv_quality);
  $("#ov-thick-sp").textContent = fmt(i.working_sp, 1);
  $("#ov-thin-sp").textContent = fmt(o.sp, 2);
  const r = l.stretch_ratios;
  $("#ov-stretch").textContent = r ? `${fmt(r[0], 3)} × ${fmt(r[1], 3)}` : "—";
  $("#ov-q").textContent = fmt(l.throughput_kg_per_h, 0);
}

/// "Reset drive…": for an operator, while connected, when the drive reports itself not ready
/// (tripped or faulted); not for a silent one, which no command reaches (the server refuses
/// it: the indicator says "silent: no status"); off while its request is in flight.
function renderDriveReset() {
  const b = $("#ov-drive-reset");
  const l = S.snap && S.snap.line;
  // Not for a drive not heard yet: the server refuses that (it may be running, ready).
  b.hidden = !(S.connected && l && !l.ready && !l.silent && l.speed_m_per_min !== null && roleAtLeast("operator"));
  b.disabled = !S.connected || S.busy.has(b);
}

/// The drive's state as the indicator says it.
const driveState = (l) => (l.silent ? "silent: no status" : l.fault ? `fault ${l.fault}` : "not ready");

$("#ov-drive-reset").addEventListener("click", async () => {
  const b = $("#ov-drive-reset"), msg = $("#ov-drive-msg");
  msg.textContent = "";
  if (!S.connected || S.busy.has(b)) return;
  // From the drive's state now: it may have come back by itself.
  if (!(await freshStatus(msg))) return;
  if (!S.connected) { msg.textContent = LOST; return; }
  const l = S.snap.line;
  if (l.ready) { msg.textContent = "the drive is ready: nothing to reset"; return; }
  if (!(await confirmChange(`Reset the cast-drum drive (${driveState(l)}): an Enable edge to the drive. ` +
    "The loops stay in MAN until an operator switches them back.")) || !S.connected) return;
  let sent = false;
  await whileBusy(b, async () => {
    // The edge takes Enable away for a moment: not sent to a drive that has come back meanwhile.
    if (!(await freshStatus(msg))) return;
    if (S.snap.line.ready) { msg.textContent = "the drive reported ready meanwhile: not reset"; return; }
    try { await api("POST", "/api/v1/line/drive-reset"); sent = true; } catch (e) { showError(msg, e); }
  });
  renderDriveReset();
  if (sent) await refreshStatus();
});

const LOOP_TEXT = {
  outer: { title: "Outer loop · thin film", pv: "µm", out: "µm (thick-sheet SP)", outUnit: "µm", spStep: 0.01, spDigits: 2 },
  inner: { title: "Inner loop · thick sheet", pv: "µm", out: "m/min (drum speed)", outUnit: "m/min", spStep: 0.1, spDigits: 1 },
};

/// A loop's setpoint as the wizard's texts show it (µm, to its entry step).
const fmtSp = (id, v) => fmt(v, LOOP_TEXT[id].spDigits);

function renderFaceplate(id, s) {
  const l = s.loops[id];
  const el = $(`.faceplate[data-loop="${id}"]`);
  if (!el.dataset.built) buildFaceplate(el, id);
  const t = LOOP_TEXT[id];
  const age = l.pv_t_ms ? Math.max(0, (s.t_ms - l.pv_t_ms) / 1000) : null;
  const set = (k, v, cls) => { const x = el.querySelector(`[data-k="${k}"]`); x.textContent = v; if (cls !== undefined) x.className = "v " + cls; };
  set("pv", `${fmt(l.pv, id === "outer" ? 3 : 1)} ${t.pv}`, qClass(l.pv_quality));
  set("quality", `${l.pv_quality}${l.pv_rejection ? " — " + l.pv_rejection : ""}${age !== null ? ` · ${fmt(age, 0)} s old` : ""}`, qClass(l.pv_quality));
  set("sp", `${fmt(l.sp, 3)} ${t.pv}${l.ramp ? ` → ${fmt(l.ramp.target, 3)} at ${fmt(l.ramp.rate_per_min, 3)} ${t.pv}/min` : ""} (${l.sp_min} … ${l.sp_max} ${t.pv})`);
  set("wsp", `${fmt(l.working_sp, 3)} ${t.pv}`);
  // In MAN the output moves to its target at the rate limit: where it is going, while it is.
  const going = l.manual_target !== null && l.manual_target !== undefined && Math.abs(l.manual_target - l.out) > 1e-9
    ? ` → ${fmt(l.manual_target, 3)} (manual target)` : "";
  set("out", `${fmt(l.out, 3)} ${t.out}${going}${l.saturated !== "none" ? " — saturated " + l.saturated : ""}`, l.saturated !== "none" ? "sev-medium" : "");
  set("limits", `out ${fmt(l.out_min, 1)} … ${fmt(l.out_max, 1)} ${t.outUnit}, rate ${fmt(l.out_rate_max, 2)} ${t.outUnit}/sample`);
  set("model", `gain ${fmt(l.model.gain, 3)} · ${l.model.source} · ${rlsText(l.model)}` +
    (l.model.identification_on_gpc === true ? " (on again back on GPC)" : ""));
  set("perf", perfText(l));
  const lm = liveMarginsText(l);
  set("margins", lm.text, lm.weak ? "sev-low" : "");
  if (id === "inner") {
    const cv = coverageText(l.margins);
    set("covers", cv.text, cv.weak ? "sev-low" : "");
  }
  el.querySelector('[data-k="mode"]').textContent = l.mode;
  for (const b of el.querySelectorAll("button[data-mode]")) {
    const m = b.dataset.mode;
    b.classList.toggle("active-mode", m === l.mode);
    // The mode in force, said to a screen reader too (not by the border alone), and which loop.
    b.setAttribute("aria-pressed", String(m === l.mode));
    b.setAttribute("aria-label", `${id} loop ${m}`);
    b.disabled = !S.connected || S.modeBusy.has(id) || m === l.mode || !l.permitted_modes.includes(m);
    b.hidden = !roleAtLeast("operator") || (id === "outer" && m === "CAS");
    const refused = (l.refused_modes || []).find((r) => r.mode === m);
    b.title = refused && m !== l.mode ? `${m} not available: ${refused.reason}` : "";
  }
  // Why a mode is not offered, said rather than left to a greyed-out button.
  const why = (l.refused_modes || []).filter((r) => r.mode !== l.mode).map((r) => `${r.mode}: ${r.reason}`);
  const whyEl = el.querySelector('[data-k="why"]');
  whyEl.textContent = why.join(" · ");
  whyEl.hidden = !roleAtLeast("operator") || why.length === 0;
  const spIn = el.querySelector('[data-k="sp-in"]');
  spIn.placeholder = `${l.sp_min} … ${l.sp_max}`;
  spIn.min = l.sp_min; spIn.max = l.sp_max;
  const outIn = el.querySelector('[data-k="out-in"]');
  outIn.placeholder = `${l.out_min} … ${l.out_max}`;
  const manual = l.mode === "MAN" && !(id === "outer" && s.loops.inner.mode !== "CAS");
  el.querySelector('[data-k="out-row"]').hidden = !manual || !roleAtLeast("operator");
  el.querySelector('[data-k="sp-row"]').hidden = !roleAtLeast("operator") || (id === "inner" && s.loops.inner.mode === "CAS");
  // A ramp is taken in AUTO only, and not while the loop's experiment moves its setpoint (the
  // server refuses both): offered only then, and a rate typed meanwhile is not sent.
  const rampOffered = l.mode === "AUTO" && !(s.excitation && s.excitation.loop === id);
  const rampLabel = el.querySelector('[data-k="ramp-label"]');
  if (rampLabel.hidden !== !rampOffered) {
    rampLabel.hidden = !rampOffered;
    if (!rampOffered) el.querySelector('[data-k="ramp-in"]').value = "";
  }
}

/** The loop's minimum-variance benchmark, or how far its window has got. */
function perfText(l) {
  const p = l.performance;
  if (l.mode === "MAN") return "— (loop open)";
  if (!p.benchmark && p.unavailable) return `no benchmark: ${p.unavailable}`;
  if (!p.benchmark && p.settling > 0) return `settling after a change: collecting in ${p.settling} samples`;
  if (!p.benchmark) return `collecting ${p.collected}/${p.needed} samples`;
  const b = p.benchmark;
  return `Harris ${fmt(b.harris, 2)} · 2σ ${fmt(b.two_sigma_pct, 3)} % (bound ${fmt(b.mv_two_sigma_pct, 3)} %) · ${b.samples} samples`;
}

function buildFaceplate(el, id) {
  const t = LOOP_TEXT[id];
  el.dataset.built = "1";
  el.innerHTML = `
    <h3><span>${t.title}</span><span>mode <strong class="live" data-k="mode">—</strong></span></h3>
    <div class="fp-grid">
      <span>PV</span><span class="v" data-k="pv">—</span>
      <span>quality</span><span class="v" data-k="quality">—</span>
      <span>setpoint</span><span class="v" data-k="sp">—</span>
      <span>working SP</span><span class="v" data-k="wsp">—</span>
      <span>output</span><span class="v" data-k="out">—</span>
      <span>limits</span><span class="v" data-k="limits">—</span>
      <span>model</span><span class="v" data-k="model">—</span>
      <span title="Harris index: 1 = no controller could do better with this loop's delay">performance</span><span class="v" data-k="perf">—</span>
      <span title="Robustness margins of the law in force on the model in use, recomputed after each change of model or tuning">margins</span><span class="v" data-k="margins">—</span>
      ${id === "inner" ? `<span title="The thick-sheet thicknesses around the one made now at which this law, unchanged, keeps the usual margins guideline, at the throughput of now: a thicker sheet is cast slower, with more gain (× the thickness ratio squared) and a longer drum → gauge 1 delay">covers</span><span class="v" data-k="covers">—</span>` : ""}
    </div>
    <div class="row fp-modes">
      <button type="button" data-mode="MAN">MAN</button>
      <button type="button" data-mode="AUTO">AUTO</button>
      <button type="button" data-mode="CAS">CAS</button>
    </div>
    <p class="muted small" data-k="why" hidden></p>
    <div class="row" data-k="sp-row">
      <label>new setpoint <input type="number" step="${t.spStep}" data-k="sp-in" aria-label="${id} loop new setpoint (${t.pv})"> ${t.pv}</label>
      <label data-k="ramp-label" title="blank: at once; along a ramp GPC aims at the setpoint one dead time ahead">ramp <input type="number" class="short" min="0" step="any" data-k="ramp-in" placeholder="at once" aria-label="${id} loop setpoint ramp (${t.pv}/min, blank: at once)"> ${t.pv}/min</label>
      <button type="button" data-k="sp-set" aria-label="Set the ${id} loop's setpoint">Set SP</button>
    </div>
    <div class="row" data-k="out-row">
      <label>manual output <input type="number" step="any" data-k="out-in" aria-label="${id} loop manual output (${t.outUnit})"> ${t.outUnit}</label>
      <button type="button" data-k="out-set" aria-label="Set the ${id} loop's output">Set output</button>
    </div>
    <p class="error" data-k="msg" role="alert"></p>`;
  const msg = el.querySelector('[data-k="msg"]');
  for (const b of el.querySelectorAll("button[data-mode]")) {
    b.addEventListener("click", () => changeMode(id, b.dataset.mode, msg));
  }
  const spSet = el.querySelector('[data-k="sp-set"]'), outSet = el.querySelector('[data-k="out-set"]');
  spSet.addEventListener("click", () =>
    changeValue(id, "setpoint", el.querySelector('[data-k="sp-in"]'), msg, el.querySelector('[data-k="ramp-in"]'), spSet));
  outSet.addEventListener("click", () =>
    changeValue(id, "output", el.querySelector('[data-k="out-in"]'), msg, null, outSet));
}

/// Asks "old → new"; true only if confirmed and the connection did not drop meanwhile.
///
/// The answer is settled the moment it is given (the form's submit, Escape, a drop), not on
/// the dialog's `close` event, which comes a frame later: a question asked in between would
/// otherwise take that event, and its answer, for its own, and the first would never settle.
function confirmChange(text) {
  const d = $("#confirm");
  // One question at a time: a second (a double click on a button that reads the status first)
  // is answered no, not left to replace the one open. Nothing is asked while disconnected.
  if (d.open || !S.connected) return Promise.resolve(false);
  settleConfirm(false);
  return new Promise((resolve) => {
    S.confirmPending = { resolve, epoch: S.epoch };
    $("#confirm-text").textContent = text;
    d.returnValue = "";
    d.showModal();
  });
}

/// A request given up because the connection dropped while the page read the status for it.
const LOST = "connection lost: nothing sent";

/// Answers the question pending, if any (a later call finds none).
function settleConfirm(ok) {
  const p = S.confirmPending;
  S.confirmPending = null;
  if (p) p.resolve(ok && S.connected && S.epoch === p.epoch);
}

$("#confirm form").addEventListener("submit", (ev) => settleConfirm(!!ev.submitter && ev.submitter.value === "ok"));
$("#confirm").addEventListener("cancel", () => settleConfirm(false));
// Any other way the dialog closes; a close event of an earlier question, arriving while the
// next one is open, is not this one's answer.
$("#confirm").addEventListener("close", () => { if (!$("#confirm").open) settleConfirm(false); });

/// A plain decimal number (`-12`, `0.5`, `1e-3`): `Number()` alone also takes `0x4B`, `0b1`.
const DECIMAL = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;

/// Reads a number from an input; refuses blanks and non-numbers with a message. A number field
/// holding text the browser cannot read has the value "" (`validity.badInput`): refused as not a
/// number, never taken for a blank.
function numberFrom(input, what) {
  if (input.validity && input.validity.badInput) throw inputError(input, `${what}: not a number`);
  const t = input.value.trim();
  if (t === "") throw inputError(input, `enter ${what}`);
  const v = DECIMAL.test(t) ? Number(t) : NaN;
  if (!Number.isFinite(v)) throw inputError(input, `${what}: "${t}" is not a number`);
  return v;
}

/// Whether an optional number field holds something (a number, or text that is not one).
const filledIn = (input) => (input.validity && input.validity.badInput) || input.value.trim() !== "";

/// A mode change as the confirmation says it, with what the server changes with it
/// (control/modes.rs, runtime/task.rs): the inner loop leaving CAS while the outer loop is in
/// AUTO forces the outer loop to MAN (`outer_forced_man`). Nothing else moves the other loop:
/// outer AUTO needs the cascade closed already, outer MAN leaves the inner loop as it is. A loop
/// whose mode changes ends its setpoint ramp where it got to, and its excitation (setpoint back
/// to the base).
/// A forgetting factor as an engineer weighs it: four decimals (0.9996 is not "1.000") and the
/// memory it gives, 1 / (1 − β) samples.
function betaText(b) {
  if (b == null || !Number.isFinite(b)) return "—";
  return b < 1 ? `${fmt(b, 4)} (memory ≈ ${Math.round(1 / (1 - b))} samples)` : `${fmt(b, 4)} (no forgetting)`;
}

function modeText(id, mode, s) {
  const o = s.loops.outer, i = s.loops.inner;
  const parts = [`${id} loop mode: ${s.loops[id].mode} → ${mode}`];
  const outerForced = id === "inner" && mode !== "CAS" && o.mode === "AUTO";
  if (outerForced) parts.push("outer loop AUTO → MAN too (the cascade opens)");
  const moved = { inner: id === "inner" && i.mode !== mode, outer: (id === "outer" && o.mode !== mode) || outerForced };
  for (const lp of ["outer", "inner"]) {
    const l = s.loops[lp];
    if (moved[lp] && l.ramp) parts.push(`the ${lp} setpoint ramp to ${fmt(l.ramp.target, 3)} µm stops where it got to`);
  }
  const x = s.excitation;
  if (x && moved[x.loop]) parts.push(`the ${x.loop} excitation ends (setpoint back to ${fmtSp(x.loop, x.base_sp)} µm)`);
  const g = s.grade;
  let gradeEnds = null;
  // Opening the cascade leaves the inner loop on the thick sheet it was following: a grade
  // whose thick sheet is another ends (runtime/task.rs, check_grade).
  if (g && id === "inner" && i.mode === "CAS" && mode !== "CAS" && i.working_sp !== g.thick_um) {
    gradeEnds = `grade ${g.name} ends (the thick sheet stays at ${fmt(i.working_sp, 1)} µm, not its ${fmt(g.thick_um, 1)} µm)`;
  }
  // A grade's ramp cut short leaves a setpoint that is not the grade's: the grade ends.
  if (!gradeEnds && g && ["outer", "inner"].some((lp) => moved[lp] && s.loops[lp].ramp && s.loops[lp].ramp.target === gradeValue(g, lp))) {
    gradeEnds = `grade ${g.name} ends (its ramp is cut short)`;
  }
  // Closing the cascade under an outer loop in MAN hands the thick-sheet setpoint, as it is, to
  // the outer output: a grade whose thick sheet is another ends (runtime/task.rs).
  const handed = x && x.loop === "inner" ? x.base_sp : i.sp;
  if (id === "inner" && mode === "CAS" && i.mode !== "CAS" && o.mode === "MAN" && s.grade && s.grade.thick_um !== handed) {
    gradeEnds = `grade ${s.grade.name} ends: the thick sheet is handed over at ${fmt(handed, 1)} µm, not its ${fmt(s.grade.thick_um, 1)} µm`;
  }
  if (gradeEnds) parts.push(gradeEnds);
  return parts.join("; ");
}

/// Confirms a mode change as `modeText` says it on the status now, then reads the status once
/// more: if what the change would do is no longer what was confirmed (another station changed a
/// mode, a grade or a ramp meanwhile), it is asked again. Resolves to whether to send it; false
/// also when the status could not be read (said in `msgEl`) or the user signed out meanwhile.
async function confirmModeChange(id, mode, msgEl) {
  // What it does, without the values that move on by themselves (the thick sheet a cascade
  // hands over follows the outer output).
  const what = (t) => t.replace(/-?\d+(\.\d+)?/g, "#");
  let text = modeText(id, mode, S.snap);
  let said = text;
  for (let k = 0; k < 3; k++) {
    if (!(await confirmChange(said))) return false;
    if (!(await freshStatus(msgEl))) return false;
    if (!S.connected) { msgEl.textContent = LOST; return false; }
    const now = modeText(id, mode, S.snap);
    if (what(now) === what(text)) return true;
    text = now;
    said = `Changed meanwhile (another station?): ${now}`;
  }
  msgEl.textContent = "the loops' state kept changing while this was confirmed; nothing was sent";
  return false;
}

async function changeMode(id, mode, msgEl) {
  if (!S.connected || S.modeBusy.has(id)) return;
  msgEl.textContent = "";
  // One change of a loop's mode at a time: its buttons stay off until this one is answered
  // (the status redraws them meanwhile), so a second cannot be confirmed and sent behind it.
  S.modeBusy.add(id);
  try {
    if (S.snap) render();
    // From the modes now: what else changes depends on the other loop's.
    if (!(await freshStatus(msgEl))) return;
    if (!S.connected) { msgEl.textContent = LOST; return; }
    if (!(await confirmModeChange(id, mode, msgEl))) return;
    await api("PUT", `/api/v1/loops/${id}/mode`, { mode });
    await refreshStatus();
  } catch (e) {
    showError(msgEl, e);
  } finally {
    S.modeBusy.delete(id);
    if (S.snap) render();
  }
}

/// The grade's setpoint of loop `lp`.
function gradeValue(g, lp) { return lp === "outer" ? g.thin_um : g.thick_um; }

/// What else a setpoint or output set by hand ends (runtime/task.rs): an experiment on the loop,
/// and the grade in force when the value is not the grade's (the outer output, the thick-sheet
/// setpoint over CAS, always; an inner setpoint in CAS is not the one followed).
function valueEnds(id, what, v, s, ramp) {
  const parts = [];
  const x = s.excitation;
  // A ramp on an excited loop is refused (the refusal says why): it ends nothing.
  if (ramp !== null && x && x.loop === id) return parts;
  if (what === "setpoint" && x && x.loop === id) parts.push(`the ${id} excitation ends (your setpoint stays)`);
  const g = s.grade;
  const followed = what === "setpoint" && !(id === "inner" && s.loops.inner.mode === "CAS");
  if (g && followed && v !== gradeValue(g, id)) {
    parts.push(`grade ${g.name} ends (not its ${id === "outer" ? "thin" : "thick"} setpoint ${gradeValue(g, id)} µm)`);
  } else if (g && what === "output" && id === "outer" && v !== g.thick_um) {
    // (Set to the grade's own thick sheet, the grade stays, as the server judges.)
    parts.push(`grade ${g.name} ends (the thick-sheet setpoint set by hand, not its ${g.thick_um} µm)`);
  }
  return parts;
}

/// Sends a setpoint or manual output; a setpoint with a rate in `rampInput` goes there along a
/// ramp. A ramp, a step over 2 % of the value, and one that ends an experiment or the grade in
/// force ask for an "old → new" confirmation saying so.
/// Out-of-range values are sent as typed: the server's refusal is shown, never clamped here.
/// True if the server took it (the caller refreshes the status).
async function sendValue(id, what, input, rampInput) {
  const v = numberFrom(input, what);
  const ramp = rampInput && !rampInput.closest("label").hidden && filledIn(rampInput)
    ? numberFrom(rampInput, "the ramp rate") : null;
  if (ramp !== null && !(ramp > 0)) throw inputError(rampInput, "the ramp rate must be > 0 (blank: at once)");
  const l = S.snap.loops[id];
  const old = what === "setpoint" ? l.sp : l.out;
  const unit = what === "setpoint" ? LOOP_TEXT[id].pv : LOOP_TEXT[id].outUnit;
  const ends = valueEnds(id, what, v, S.snap, ramp).map((p) => `; ${p}`).join("");
  // A thick-sheet setpoint (the inner one, or the outer output by hand) outside what the inner
  // loop's law covers at this throughput is said, and confirmed.
  const o = S.snap.loops.outer, i = S.snap.loops.inner;
  // The thin film's setpoint with the cascade closed moves the thick sheet by the stretch now.
  const thick = (id === "inner" && what === "setpoint") || (id === "outer" && what === "output") ? v
    : id === "outer" && what === "setpoint" && i.mode === "CAS" && o.mode === "AUTO" && o.pv_quality === "good" && o.pv > 0 ? v * o.out / o.pv : null;
  const warn = thick !== null ? coverageWarning(thick, i) : "";
  if (ramp !== null) {
    const minutes = Math.abs(v - old) / ramp;
    if (!(await confirmChange(`${id} ${what}: ${fmt(old, 3)} ${unit} → ${fmt(v, 3)} ${unit} at ${ramp} ${LOOP_TEXT[id].pv}/min (${fmt(minutes, 1)} min)${ends}${warn}`))) return false;
  } else if (Math.abs(v - old) > 0.02 * Math.abs(old) || ends || warn) {
    if (!(await confirmChange(`${id} ${what}: ${fmt(old, 3)} ${unit} → ${fmt(v, 3)} ${unit}${ends}${warn}`))) return false;
  }
  if (!S.connected) return false;
  await api("PUT", `/api/v1/loops/${id}/${what}`, ramp !== null ? { value: v, ramp_per_min: ramp } : { value: v });
  input.value = "";
  if (rampInput) rampInput.value = "";
  return true;
}

/// A faceplate's "Set SP" / "Set output": `btn` stays off until the server answered.
async function changeValue(id, what, input, msgEl, rampInput, btn) {
  if (!S.connected || S.busy.has(btn)) return;
  msgEl.textContent = "";
  const fields = { value: input, ramp_per_min: rampInput };
  clearInvalid(fields);
  let sent = false;
  try { sent = await whileBusy(btn, () => sendValue(id, what, input, rampInput)); } catch (e) { showError(msgEl, e, fields); }
  if (sent) await refreshStatus();
}

// ---------------------------------------------------------------- alarms & events

function alarmHtml(a) {
  return `<span class="alarm sev-${a.severity} state-${a.state}">${a.id}</span>`;
}

function renderAlarms(s) {
  const active = s.alarms;
  // Everything below follows from the alarms, the shelves and the connection.
  // A refused Ack from the banner is said while that alarm still waits for one.
  if (S.bannerError && !active.some((a) => a.id === S.bannerError.id && a.state !== "active_acked")) S.bannerError = null;
  const key = JSON.stringify(active) + JSON.stringify(s.shelved) + S.connected + [...S.acking].join() + JSON.stringify(S.bannerError);
  if (key === S.alarmsKey) return;
  S.alarmsKey = key;
  const banner = $("#alarm-banner");
  // Keyboard focus is kept through the redraw: on the same alarm's Ack, else (after an Ack: its
  // button goes off, which drops the focus, then away) the next one in the same place, else
  // that place itself; not back at the top of the page.
  const f = document.activeElement;
  const table = $("#alarm-table");
  const focusWas = f && f !== document.body && (banner.contains(f) || table.contains(f))
    ? { inBanner: banner.contains(f), id: f.dataset ? f.dataset.id : undefined }
    : (S.ackFocus && (!f || f === document.body) ? S.ackFocus : null);
  banner.hidden = active.length === 0 && s.shelved.length === 0;
  // An operator acknowledges from the banner on any tab, or from the alarm table.
  const ack = (a) => roleAtLeast("operator") && a.state !== "active_acked"
    ? `<button class="small ack" data-id="${a.id}" aria-label="Acknowledge ${a.id}" ${S.connected && !S.acking.has(a.id) ? "" : "disabled"}>Ack</button>`
    : "";
  const shelvedNote = s.shelved.length ? [`<span class="muted">shelved: ${s.shelved.map((x) => escapeHtml(x.id)).join(", ")}</span>`] : [];
  banner.innerHTML = active.map((a) => `${alarmHtml(a)} ${a.state.replace("_", " ")}: ${escapeHtml(a.message)} ${ack(a)}`)
    .concat(shelvedNote, S.bannerError ? [`<span id="alarm-banner-msg" class="error">${escapeHtml(S.bannerError.text)}</span>`] : []).join("<br>");
  renderShelved(s);
  const tb = $("#alarm-table tbody");
  tb.innerHTML = active.map((a) => `<tr>
      <td>${alarmHtml(a)}</td><td>${a.id}</td><td>${a.state.replace("_", " ")}</td><td>${escapeHtml(a.message)}</td>
      <td>${iso(a.raised_ms)}</td>
      <td>${ack(a)}</td>
    </tr>`).join("") || `<tr><td colspan="6" class="muted">no alarms</td></tr>`;
  if (focusWas) {
    const box = focusWas.inBanner ? banner : $("#alarm-table");
    const next = box.querySelector(`button.ack[data-id="${focusWas.id}"]:not([disabled])`) || box.querySelector("button.ack:not([disabled])");
    if (next) next.focus(); else if (!box.hidden) box.focus();
  }
  for (const b of [...tb.querySelectorAll("button.ack"), ...banner.querySelectorAll("button.ack")]) {
    const inBanner = !!b.closest("#alarm-banner");
    b.addEventListener("click", async () => {
      const id = b.dataset.id;
      if (S.acking.has(id)) return;
      S.ackFocus = { inBanner, id };
      $("#alarm-msg").textContent = "";
      S.bannerError = null;
      // Off until the server answered, in the rows drawn meanwhile too.
      S.acking.add(id);
      b.disabled = true;
      let done = false;
      try { await api("POST", `/api/v1/alarms/${id}/ack`); done = true; }
      catch (e) { if (inBanner && !voided(e)) S.bannerError = { id, text: errorText(e) }; else showError($("#alarm-msg"), e); }
      finally {
        S.acking.delete(id);
        b.disabled = !S.connected;
        if (S.snap) renderAlarms(S.snap);
        S.ackFocus = null;
      }
      if (done) await refreshStatus();
    });
  }
}

/// Alarms whose unshelve request is in flight.
const UNSHELVING = new Set();

function renderShelved(s) {
  const sel = $("#shelve-id");
  const keep = sel.value;
  // Active alarms only: a cleared one is acknowledged, not shelved (the server refuses it).
  const active = s.alarms.filter((a) => a.state !== "cleared_unacked");
  sel.innerHTML = active.map((a) => `<option value="${a.id}">${a.id}</option>`).join("") || `<option value="">(no active alarm)</option>`;
  if (active.some((a) => a.id === keep)) sel.value = keep;
  const m = $("#shelve-minutes");
  // (A field holding what the browser cannot read as a number also reads "": kept, to be refused.)
  if (m.value === "" && !m.validity.badInput && document.activeElement !== m) m.value = 60;
  const tb = $("#shelved-table tbody");
  tb.innerHTML = s.shelved.map((x) => `<tr>
      <td>${escapeHtml(x.id)}</td><td>${escapeHtml(x.by)}</td><td>${iso(x.until_ms)}</td><td>${escapeHtml(x.reason)}</td>
      <td>${roleAtLeast("operator") ? `<button class="small unshelve" data-id="${escapeHtml(x.id)}" ${S.connected && !UNSHELVING.has(x.id) ? "" : "disabled"}>Unshelve</button>` : ""}</td>
    </tr>`).join("") || `<tr><td colspan="5" class="muted">none</td></tr>`;
  for (const b of tb.querySelectorAll("button.unshelve")) {
    b.addEventListener("click", async () => {
      $("#alarm-msg").textContent = "";
      // Once: the table is drawn again with each status, the button with it, until the answer.
      const id = b.dataset.id;
      if (UNSHELVING.has(id)) return;
      UNSHELVING.add(id);
      b.disabled = true;
      try { await api("POST", `/api/v1/alarms/${id}/unshelve`); await refreshStatus(); }
      catch (e) { showError($("#alarm-msg"), e); }
      finally { UNSHELVING.delete(id); }
    });
  }
}

$("#shelve-btn").addEventListener("click", async () => {
  $("#alarm-msg").textContent = "";
  const fields = { id: $("#shelve-id"), minutes: $("#shelve-minutes"), reason: $("#shelve-reason") };
  clearInvalid(fields);
  const id = $("#shelve-id").value;
  if (!id) { $("#alarm-msg").textContent = "no alarm to shelve"; return; }
  let minutes;
  try { minutes = numberFrom($("#shelve-minutes"), "the minutes"); } catch (e) { showError($("#alarm-msg"), e); return; }
  const reason = $("#shelve-reason").value;
  // The server wants a reason (the audit trail's): asked for before the confirmation.
  if (reason.trim() === "") { showError($("#alarm-msg"), inputError($("#shelve-reason"), "reason: say why the alarm is shelved")); return; }
  if (!(await confirmChange(`Shelve ${id} for ${minutes} min: ${reason}`))) return;
  // Locked while the request runs: a second click is not a second shelve.
  await whileBusy($("#shelve-btn"), async () => {
    try {
      await api("POST", `/api/v1/alarms/${id}/shelve`, { minutes, reason });
      $("#shelve-reason").value = "";
      await refreshStatus();
    } catch (e) { showError($("#alarm-msg"), e, fields); }
  });
});

function escapeHtml(t) {
  return String(t ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

/// The first page of the event list, afresh. `keepOlder` (a resync of the live socket): the
/// older pages the operator had loaded stay below it, not dropped unasked.
async function loadEvents(keepOlder = false) {
  const kind = $("#ev-kind").value;
  const shownKind = S.evKind;
  const gen = (S.evGen += 1);
  try {
    const since = (S.snap ? S.snap.t_ms : Date.now()) - 7 * 86400e3;
    const rows = await api("GET", `/api/v1/events?limit=${S.evPage}&order=desc${kind ? "&kind=" + kind : ""}&since=${encodeURIComponent(iso(since))}`);
    // A newer load (another kind chosen meanwhile) is on its way: this answer is not the list.
    if (gen !== S.evGen) return;
    const last = rows[rows.length - 1];
    const full = rows.length === S.evPage;
    // Stored events listed before that come after this page, in its order (time, then id).
    // Only where the fresh page meets them (an event of it already listed): after an outage
    // with more events than a page, keeping them would hide the hole between.
    const listed = new Set(S.events.filter((e) => e.id).map((e) => e.id));
    const meets = rows.some((r) => listed.has(r.id));
    const older = keepOlder === true && kind === shownKind && full && meets
      ? S.events.filter((e) => e.id && (!kind || e.kind === kind) && (e.t_ms < last.t_ms || (e.t_ms === last.t_ms && e.id < last.id)))
      : [];
    const list = rows.concat(older);
    // Live events that arrived meanwhile may not be written yet: kept, in their place by time;
    // but not one older than all that is listed of a full page, whose stored copy comes with
    // an older page.
    const oldest = list[list.length - 1];
    const pending = S.events.filter((e) => !e.id && !rows.some((x) => sameEvent(x, e)) && (!kind || e.kind === kind) &&
      (!full || e.t_ms >= oldest.t_ms));
    // (Oldest first, so that live events of one millisecond keep their order.)
    for (const e of pending.reverse()) list.splice(timeIndex(list, e), 0, e);
    S.events = list;
    S.evShown = S.evPage + older.length;
    S.evSince = since;
    S.evKind = kind;
    $("#ev-msg").textContent = "";
    $("#ev-end").textContent = "";
    renderEvents();
  } catch (e) {
    if (gen !== S.evGen || voided(e)) return;
    // Not left looking current: the list is what it was, and says it could not be refreshed.
    $("#ev-msg").textContent = `the events could not be loaded: ${errorText(e)}`;
  }
}

/// The page before the oldest event listed, older than the first page's seven days too: the
/// server goes on after that event by (time, id), so events sharing a millisecond are not
/// skipped or listed twice.
async function loadOlderEvents() {
  if (S.evOlderBusy) return; // a second click would ask for the same page again
  const kind = $("#ev-kind").value;
  const gen = S.evGen;
  const stored = S.events.filter((e) => e.id && (!kind || e.kind === kind));
  const last = stored[stored.length - 1];
  S.evOlderBusy = true;
  try {
    // None listed: the events before the first page's seven days.
    const q = last ? `&after=${last.id}` : `&since=${encodeURIComponent(iso(0))}&until=${encodeURIComponent(iso(S.evSince - 1))}`;
    const rows = await api("GET", `/api/v1/events?limit=${S.evPage}&order=desc${kind ? "&kind=" + kind : ""}${q}`);
    // The list was loaded afresh (refresh, another kind) meanwhile: this page belongs to the
    // old one, and appending it would leave a gap.
    if (gen !== S.evGen || kind !== $("#ev-kind").value) return;
    const known = new Set(S.events.filter((e) => e.id).map((e) => e.id));
    S.events = S.events.concat(rows.filter((e) => !known.has(e.id)));
    S.evShown = S.events.filter((e) => !kind || e.kind === kind).length;
    $("#ev-msg").textContent = "";
    $("#ev-end").textContent = rows.length < S.evPage ? "no older events" : "";
    renderEvents();
  } catch (e) {
    if (!voided(e)) $("#ev-msg").textContent = `the older events could not be loaded: ${errorText(e)}`;
  } finally {
    S.evOlderBusy = false;
  }
}

/// Where `e` goes in a list newest first (time, then id): before the first event no newer. A
/// live event (no id yet) is the newest of its millisecond.
function timeIndex(list, e) {
  const i = list.findIndex((x) => x.t_ms <= e.t_ms);
  return i < 0 ? list.length : i;
}

/// A live event, in its place by time: a note dated back goes among the events of then, not at
/// the top. One older than every event loaded, with more before them to be had, is left to the
/// page it belongs to ("Older events" brings it), not put after the last one loaded.
function addLiveEvent(e) {
  const at = timeIndex(S.events, e);
  if (at === S.events.length && S.events.length >= S.evShown) return;
  S.events.splice(at, 0, e);
  S.events.length = Math.min(S.events.length, S.evShown + 200);
  renderEvents();
}

function renderEvents() {
  const kind = $("#ev-kind").value;
  const rows = S.events.filter((e) => !kind || e.kind === kind).slice(0, S.evShown);
  $("#ev-table tbody").innerHTML = rows.map((e) => `<tr>
      <td>${iso(e.t_ms)}</td><td>${escapeHtml(e.kind)}</td><td>${escapeHtml(e.user || "")}</td><td>${escapeHtml(e.action || "")}</td>
      <td>${e.old !== null && e.old !== undefined ? escapeHtml(e.old) + " → " + escapeHtml(e.new) : ""}</td>
      <td>${escapeHtml(e.result || "")}</td><td>${escapeHtml(e.message)}</td></tr>`).join("");
}

$("#ev-kind").addEventListener("change", loadEvents);
$("#ev-refresh").addEventListener("click", loadEvents);
$("#ev-older").addEventListener("click", loadOlderEvents);

// ---------------------------------------------------------------- trends

const TREND_TAGS = {
  // The outer loop's PV is its window mean (8 scans); each scan of gauge 2 is shown too.
  outer: ["outer.pv", "outer.sp", "outer.out", "thin.scan"],
  // The drum's measured speed beside the command: during a trip or a saturation what it did.
  inner: ["inner.pv", "inner.sp", "inner.out", "drive.speed"],
  // Both 0…1: how close each loop is to the minimum-variance bound, and how robust its law is
  // on its model (guideline ≥ 0.5).
  perf: ["inner.harris", "outer.harris", "inner.modulus_margin", "outer.modulus_margin"],
};
const TREND_IDS = Object.keys(TREND_TAGS);

function chartSeries(id) {
  if (id === "perf") {
    return {
      // The index exists only while a loop is closed with a full window: keep this chart's time
      // axis on the requested range, aligned with the loop charts above, not on its own data.
      scales: { x: { time: true, range: () => trendRange().map((t) => t / 1000) }, y: { range: [0, 1] } },
      series: [
        {},
        { label: "inner Harris", stroke: "#1a1a1a", width: 1.5, scale: "y" },
        { label: "outer Harris", stroke: "#2a5db0", width: 1.5, scale: "y" },
        { label: "inner modulus margin", stroke: "#1a1a1a", dash: [6, 4], width: 1, scale: "y" },
        { label: "outer modulus margin", stroke: "#2a5db0", dash: [6, 4], width: 1, scale: "y" },
      ],
      axes: [{}, { scale: "y" }],
    };
  }
  return {
    scales: { x: { time: true }, y: {}, out: {} },
    series: [
      {},
      { label: id === "outer" ? "thin film µm" : "thick sheet µm", stroke: "#1a1a1a", width: 1.5, scale: "y" },
      { label: "setpoint", stroke: "#555", dash: [6, 4], width: 1, scale: "y" },
      { label: id === "outer" ? "output µm" : "speed m/min", stroke: "#2a5db0", width: 1, scale: "out" },
    ].concat(id === "outer"
      ? [{ label: "thin film per scan µm", stroke: "#999", width: 1, scale: "y" }]
      : [{ label: "actual speed m/min", stroke: "#8fb0e0", dash: [2, 3], width: 1, scale: "out" }]),
    axes: [{}, { scale: "y" }, { scale: "out", side: 1, grid: { show: false } }],
  };
}

function makeChart(id) {
  const el = $(`#chart-${id}`);
  const opts = {
    width: Math.max(300, el.clientWidth || 900),
    height: 240,
    ...chartSeries(id),
    cursor: { drag: { x: true, y: false } },
    // UTC, as every time in the tables and the API: a marker and its row say the same time.
    tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC"),
    hooks: {
      draw: [drawMarkers],
      setSelect: [(u) => {
        if (u.select.width < 5) return;
        const from = u.posToVal(u.select.left, "x") * 1000;
        const to = u.posToVal(u.select.left + u.select.width, "x") * 1000;
        u.setSelect({ width: 0, height: 0 }, false);
        S.trend.live = false;
        S.trend.from = from; S.trend.to = to;
        loadTrends();
      }],
    },
  };
  const u = new uPlot(opts, [[], ...TREND_TAGS[id].map(() => [])], el);
  // Charts made while their tab was hidden get their real width once shown (tablets too).
  new ResizeObserver(() => { if (el.clientWidth > 0) u.setSize({ width: el.clientWidth, height: 240 }); }).observe(el);
  return u;
}

/// The events the trends mark: notes, mode changes (an operator's or forced), and operators'
/// changes that took effect.
// (A grade an operator applied or ended shows as their action; one the line ended, a shed
// cutting its ramp short, as its own `grade` event.)
const markedEvent = (e) => e.kind === "note" || e.kind === "mode" || (e.kind === "operator" && e.result === "ok") ||
  (e.kind === "grade" && !e.user);
/// A marker's line: notes solid, mode changes dashed, other changes dotted (never colour alone).
const markerDash = (e) =>
  e.kind === "note" ? [] : e.kind === "mode" || (e.action || "").endsWith(".mode") ? [6, 4] : [2, 3];

function drawMarkers(u) {
  const list = S.trend.events;
  const { left, top, width, height } = u.bbox;
  const ctx = u.ctx;
  ctx.save();
  ctx.lineWidth = devicePixelRatio || 1;
  for (const e of list) {
    const x = u.valToPos(e.t_ms / 1000, "x", true);
    if (!(x >= left && x <= left + width)) continue;
    ctx.strokeStyle = e.kind === "note" ? "#1a1a1a" : "#666";
    ctx.setLineDash(markerDash(e).map((d) => d * (devicePixelRatio || 1)));
    ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + height); ctx.stroke();
  }
  ctx.restore();
}

/// Redraws the trend charts (their markers) without new data.
function redrawTrends() {
  for (const id of TREND_IDS) if (S.trend.charts[id]) S.trend.charts[id].redraw(false);
}

function renderTrendEvents() {
  const rows = S.trend.events.slice().sort((a, b) => b.t_ms - a.t_ms).slice(0, 100);
  $("#trend-events tbody").innerHTML = rows.map((e) => {
    const what = e.kind === "operator" && e.old !== null && e.old !== undefined ? `${e.action}: ${e.old} → ${e.new}` : e.message;
    return `<tr><td>${iso(e.t_ms)}</td><td>${escapeHtml(e.kind)}</td><td>${escapeHtml(e.user || "")}</td><td class="text">${escapeHtml(what)}</td></tr>`;
  }).join("");
}

/// Same event (one from the history, one live: the live one has no id yet).
const sameEvent = (a, b) => a.t_ms === b.t_ms && a.kind === b.kind && a.message === b.message && a.user === b.user;

async function loadTrendEvents(from, to, token) {
  try {
    // Live: everything up to now (an event newer than the last status is not left out).
    const until = S.trend.live ? "" : `&until=${encodeURIComponent(iso(to))}`;
    const q = `since=${encodeURIComponent(iso(from))}${until}&kind=note,mode,operator,grade&result=ok&limit=1000&order=desc`;
    const list = (await api("GET", `/api/v1/events?${q}`)).filter(markedEvent);
    if (token !== S.trend.token) return;
    // Live events that arrived meanwhile may not be written yet: kept.
    const pending = S.trend.events.filter((e) => !e.id && e.t_ms >= from && !list.some((x) => sameEvent(x, e)));
    S.trend.events = list.concat(pending);
    renderTrendEvents();
    redrawTrends();
  } catch (e) {
    if (token !== S.trend.token || voided(e)) return;
    // Emptied, not left showing another window's events, and said so in the table.
    S.trend.events = [];
    redrawTrends();
    $("#trend-events tbody").innerHTML =
      `<tr><td colspan="4" class="text">events not loaded (${escapeHtml(errorText(e))}); ◀ ▶ or live to try again</td></tr>`;
  }
}

/// A live event: marked on the trends when it is one they show.
function onTrendEvent(e) {
  if (!S.trend.live || !markedEvent(e)) return;
  S.trend.events.push(e);
  if (!pruneTrendEvents()) renderTrendEvents();
}

/// Live: events that have left the window leave the list (and the table); true if any did.
function pruneTrendEvents() {
  const [from] = trendRange();
  const list = S.trend.events;
  if (!list.some((x) => x.t_ms < from)) return false;
  S.trend.events = list.filter((x) => x.t_ms >= from);
  renderTrendEvents();
  return true;
}

$("#note-add").addEventListener("click", async () => {
  const btn = $("#note-add"), msg = $("#note-msg");
  if (S.busy.has(btn)) return;
  msg.textContent = "";
  const fields = { text: $("#note-text"), at: $("#note-ago") };
  clearInvalid(fields);
  const text = $("#note-text").value.trim();
  if (!text) { showError(msg, inputError($("#note-text"), "enter the note")); return; }
  let ago = 0;
  // Blank is now; text that is not a number is refused (the field's value is "" then too).
  if (filledIn($("#note-ago"))) {
    try { ago = numberFrom($("#note-ago"), "minutes ago"); } catch (e) { showError(msg, e); return; }
    if (!(ago >= 0 && ago < 10080)) { showError(msg, inputError($("#note-ago"), "minutes ago: 0 … 10079 (within the last week)")); return; }
  }
  if (!haveSnap("#note-msg")) return;
  const body = { text };
  if (ago > 0) body.at = iso(S.snap.t_ms - ago * 60000);
  await whileBusy(btn, async () => {
    try {
      const n = await api("POST", "/api/v1/notes", body);
      $("#note-text").value = ""; $("#note-ago").value = "0";
      // Live, the note comes over the WebSocket; a view of the past shows it from the answer
      // (the historian may not have written it yet).
      const [from, to] = trendRange();
      if (!S.trend.live && n.t_ms >= from && n.t_ms <= to) {
        S.trend.events = S.trend.events.concat([{ t_ms: n.t_ms, kind: "note", user: n.user, message: n.text }]);
        renderTrendEvents();
        redrawTrends();
      }
    } catch (e) { showError(msg, e, fields); }
  });
});

function trendRange() {
  const now = S.snap ? S.snap.t_ms : Date.now();
  if (S.trend.live) return [now - S.trend.windowS * 1000, now + 1];
  return [S.trend.from, S.trend.to];
}

/// The tags' `[t_ms, value]` points on one time axis for uPlot (seconds; bucket starts coincide
/// per query). A time one tag has and another not is a gap in that one (a bad measurement is not
/// logged). A stretch with nothing logged at all (the server or the line down) is a gap in every
/// line, not a straight line across it: wherever consecutive times are more than three usual
/// spacings apart (the median spacing, at least one loop period), a row of nulls goes in.
function mergeTrend(series, periodMs) {
  const times = new Map();
  series.forEach((points, k) => {
    for (const p of points) {
      if (!times.has(p[0])) times.set(p[0], series.map(() => null));
      times.get(p[0])[k] = p[1];
    }
  });
  const ts = Array.from(times.keys()).sort((a, b) => a - b);
  const steps = ts.slice(1).map((t, i) => t - ts[i]).sort((a, b) => a - b);
  const usual = Math.max(steps.length ? steps[steps.length >> 1] : 0, periodMs);
  const rows = [];
  ts.forEach((t, i) => {
    if (i > 0 && t - ts[i - 1] > 3 * usual) rows.push([ts[i - 1] + usual, series.map(() => null)]);
    rows.push([t, times.get(t)]);
  });
  return [rows.map((r) => r[0] / 1000), ...series.map((_, k) => rows.map((r) => r[1][k]))];
}

async function loadTrends() {
  const token = (S.trend.token = (S.trend.token || 0) + 1);
  const [from, to] = trendRange();
  loadTrendEvents(from, to, token);
  const failed = [];
  for (const id of TREND_IDS) {
    if (!S.trend.charts[id]) S.trend.charts[id] = makeChart(id);
    try {
      const tags = TREND_TAGS[id];
      const h = await api("GET", `/api/v1/history?tags=${tags.join(",")}&from=${encodeURIComponent(iso(from))}&to=${encodeURIComponent(iso(to))}&max_points=800`);
      if (token !== S.trend.token) return; // a newer zoom or pan is on its way
      const data = mergeTrend(tags.map((tag) => h.tags[tag].points), linePeriodMs());
      S.trend.data[id] = data;
      S.trend.charts[id].setData(data);
    } catch (e) {
      if (token !== S.trend.token || voided(e)) return;
      // Emptied rather than left showing another window's data (live samples are not added to
      // it either), and said so.
      S.trend.data[id] = null;
      S.trend.charts[id].setData([[], ...TREND_TAGS[id].map(() => [])]);
      failed.push(`${id}: ${errorText(e)}`);
    }
  }
  $("#trend-msg").textContent = failed.length ? `trend not loaded (${failed.join("; ")}); ◀ ▶ or live to try again` : "";
}

function onSample(msg) {
  if (!S.trend.live) return;
  // Live points are kept at the history's resolution (window / 800): a 7-day window holds
  // 800 points, not every 15-s sample.
  const bucket = S.trend.windowS / 800;
  for (const id of TREND_IDS) {
    const d = S.trend.data[id];
    if (!d) continue;
    const t = msg.t_ms / 1000;
    const vals = TREND_TAGS[id].map((tag) => (tag in msg.values ? msg.values[tag] : null));
    const n = d[0].length;
    if (n && t - d[0][n - 1] < bucket) {
      vals.forEach((v, k) => { d[k + 1][n - 1] = v ?? d[k + 1][n - 1]; });
    } else {
      d[0].push(t);
      vals.forEach((v, k) => d[k + 1].push(v));
    }
    let drop = 0;
    while (drop < d[0].length && d[0][drop] < t - S.trend.windowS) drop++;
    if (drop) for (const a of d) a.splice(0, drop);
  }
  if (S.tab === "trends" && !S.trend.redraw) {
    S.trend.redraw = requestAnimationFrame(() => {
      S.trend.redraw = 0;
      pruneTrendEvents();
      for (const id of TREND_IDS) if (S.trend.data[id] && S.trend.charts[id]) S.trend.charts[id].setData(S.trend.data[id]);
    });
  }
}

// The CSV is of what is shown now: the charts' visible range. Fetched by the page, so a refusal
// (a session that ended, a busy historian) is said here rather than saved as the file.
$("#trend-csv").addEventListener("click", async (ev) => {
  ev.preventDefault();
  const u = S.trend.charts.outer;
  const [from, to] = u && Number.isFinite(u.scales.x.min) ? [u.scales.x.min * 1000, u.scales.x.max * 1000] : trendRange();
  const tags = TREND_IDS.flatMap((id) => TREND_TAGS[id]).join(",");
  const path = `/api/v1/history.csv?tags=${tags}&from=${encodeURIComponent(iso(from))}&to=${encodeURIComponent(iso(to + 1))}&max_points=800`;
  // Its own message: the trends' (a load that failed) stays as it is.
  const msg = $("#trend-csv-msg");
  msg.textContent = "";
  try {
    const text = await api("GET", path, undefined, 2 * API_TIMEOUT_MS);
    const a = document.createElement("a");
    a.href = URL.createObjectURL(new Blob([text], { type: "text/csv" }));
    a.download = "filmline-trend.csv";
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 60000);
  } catch (e) {
    if (e.status === 401) { signedOut(); return; }
    if (!voided(e)) msg.textContent = `the CSV could not be had: ${errorText(e)}`;
  }
});

$("#trend-window").addEventListener("change", (e) => {
  S.trend.windowS = Number(e.target.value);
  S.trend.live = true;
  sessionStorage.setItem("filmline.trendWindow", String(S.trend.windowS));
  loadTrends();
});
// The chosen window survives a reload.
{
  const w = Number(sessionStorage.getItem("filmline.trendWindow"));
  if ([600, 3600, 28800, 86400, 604800].includes(w)) { S.trend.windowS = w; $("#trend-window").value = String(w); }
}
$("#trend-live").addEventListener("click", () => { S.trend.live = true; loadTrends(); });
function shiftTrend(sign) {
  const [from, to] = trendRange();
  const span = to - from;
  S.trend.live = false;
  S.trend.from = from + sign * span / 2; S.trend.to = to + sign * span / 2;
  loadTrends();
}
$("#trend-back").addEventListener("click", () => shiftTrend(-1));
$("#trend-fwd").addEventListener("click", () => shiftTrend(1));

// ---------------------------------------------------------------- commissioning wizard

function check(ok, text) { return `<li class="${ok ? "ok" : "no"}">${escapeHtml(text)}</li>`; }

/// Polynomial coefficients as shown: four decimals, comma-separated.
const coefList = (v) => v.map((x) => fmt(x, 4)).join(", ");

/// Why the identifier's last sample did not update the estimate (`model.last_skip`).
const SKIP_TEXT = {
  manual: "loop in MAN", saturated: "output saturated", frozen: "frozen", bad_data: "bad measurement",
  gap: "restarting after a gap in the data", warm_up: "warming up", not_excited: "not excited (nothing moves)",
  dead_zone: "prediction error within the dead zone",
};

/// The identifier in a few words: frozen, or on and either adapting or why not at the last sample.
function rlsText(m) {
  if (!m.identification) return "RLS frozen";
  if (m.last_skip == null) return "RLS on · adapting";
  return `RLS on · not adapting: ${SKIP_TEXT[m.last_skip] ?? m.last_skip}`;
}

function modelText(m) {
  return `A = [${coefList(m.a)}]\nB = [${coefList(m.b)}]  d = ${m.delay}\n` +
    `gain ${fmt(m.gain, 4)} · ${m.source}${m.last_update_ms ? " " + iso(m.last_update_ms) : ""} · updates ${m.updates} · β ${betaText(m.beta)} (β_min ${m.beta_min})` +
    `${m.last_rejection ? "\nlast rejection: " + m.last_rejection : ""}\n${rlsText(m)}` +
    (m.identification_on_gpc == null ? "" : ` (back on GPC: ${m.identification_on_gpc ? "running" : "frozen"})`);
}

function renderWizard(s) {
  const o = s.loops.outer, i = s.loops.inner;
  const names = { step1: "step 1 — tune the inner loop", step2: "step 2 — cascade closed, outer loop identifying", done: "commissioned" };
  $("#wiz-step").textContent = names[s.commissioning.step] || s.commissioning.step;
  $("#wiz-1-pre").innerHTML = [
    check(o.mode === "MAN" && i.mode !== "CAS", "outer loop in MAN (cascade open)"),
    check(i.pv_quality === "good", "thick-sheet measurement good"),
    check(i.mode === "AUTO", "inner loop in AUTO"),
    check(s.commissioning.inner_identified, "inner model identified (or loaded)"),
  ].join("");
  $("#wiz-2-pre").innerHTML = [
    check(i.mode !== "MAN" && i.pv_quality === "good", "inner loop in AUTO (or CAS) with a good measurement"),
    check(s.commissioning.inner_identified, "inner model identified (step 1, or loaded)"),
    check(o.pv_quality === "good", "thin-film measurement good"),
    check(i.mode === "CAS", "cascade closed (inner CAS)"),
    check(o.mode === "AUTO", "outer loop in AUTO"),
    check(s.commissioning.outer_identified, "outer model identified (or loaded)"),
  ].join("");
  $("#wiz-inner-model").textContent = modelText(i.model);
  $("#wiz-outer-model").textContent = modelText(o.model);
  // The check after tuning: how near the loop runs to the best any controller could do.
  $("#wiz-inner-perf").textContent = `performance: ${perfText(i)}`;
  $("#wiz-outer-perf").textContent = `performance: ${perfText(o)}`;
  for (const id of ["inner", "outer"]) renderExcitation(id, s);
  $("#wiz-inner-sp").placeholder = `${i.sp_min} … ${i.sp_max} (now ${fmt(i.sp, 1)})`;
  // In CAS the thick-sheet setpoint is the outer loop's output (the faceplate hides its input
  // then): not offered here either.
  const cas = i.mode === "CAS";
  for (const sel of ["#wiz-inner-sp", "#wiz-inner-sp-set"]) {
    $(sel).disabled = !S.connected || S.busy.has($(sel)) || cas;
    $(sel).title = cas ? "in CAS the outer loop sets the thick-sheet setpoint" : "";
  }
  $("#wiz-outer-sp").placeholder = `${o.sp_min} … ${o.sp_max} (now ${fmt(o.sp, 2)})`;
  // The mode buttons as the faceplates': only for a mode permitted now, not the one in force.
  for (const [sel, l, m] of [["#wiz-inner-auto", i, "AUTO"], ["#wiz-cas", i, "CAS"], ["#wiz-outer-auto", o, "AUTO"]]) {
    $(sel).disabled = !S.connected || S.busy.has($(sel)) || l.mode === m || !l.permitted_modes.includes(m);
  }
  stepResponseDue();
}

/// How often the step response may be redrawn while identification moves the model (ms): the
/// status comes every second, and at a simulator's speed-up the model moves between any two.
const STEP_REDRAW_MS = 5000;

/// The inner model's step response (a `POST /design`), on the commissioning tab only: drawn
/// when the tab is shown, then as the model moves, at most every [`STEP_REDRAW_MS`] (the last
/// model is drawn when that time is up).
function stepResponseDue() {
  if (!S.snap || !S.connected || S.tab !== "wizard") return;
  const i = S.snap.loops.inner;
  const key = i.model.a.join() + i.model.b.join();
  if (key === S.stepKey) return;
  const wait = S.stepDrawnAt + STEP_REDRAW_MS - performance.now();
  if (wait > 0) {
    if (!S.stepTimer) S.stepTimer = setTimeout(() => { S.stepTimer = null; stepResponseDue(); }, wait);
    return;
  }
  S.stepKey = key;
  S.stepDrawnAt = performance.now();
  drawStepResponse(i);
}

async function drawStepResponse(l) {
  const token = (S.stepToken += 1);
  try {
    const d = await api("POST", "/api/v1/design", { a: l.model.a, b: l.model.b, delay: l.model.delay, n1: l.tuning.n1, n2: Math.max(l.tuning.n2, l.model.delay + 12), nu: 1, lambda: l.tuning.lambda, samples: 2 });
    if (token !== S.stepToken) return; // a newer model's is on its way
    const g = d.step_response;
    const data = [g.map((_, k) => k + 1), g];
    const el = $("#wiz-inner-step");
    if (S.stepChart) S.stepChart.destroy();
    el.textContent = ""; // a failure's words
    S.stepChart = new uPlot({ width: Math.max(300, el.clientWidth || 400), height: 160, scales: { x: { time: false } },
      series: [{ label: "sample" }, { label: "inner model step response (%/%)", stroke: "#1a1a1a" }] }, data, el);
  } catch (e) {
    if (token !== S.stepToken || e instanceof Superseded) return;
    // Not the last model's chart under this one's text: cleared, said, and asked again at the
    // next redraw.
    if (S.stepChart) { S.stepChart.destroy(); S.stepChart = null; }
    $("#wiz-inner-step").textContent = `step response not drawn: ${e.message}`;
    S.stepKey = null;
  }
}

/// `fields`: the step's inputs by the API's field names, marked when an error names one.
function wizardAction(btn, msgSel, fn, fields = {}) {
  const el = $(btn);
  el.addEventListener("click", async () => {
    // One request per step: a second click while the first is answered sends nothing.
    if (S.busy.has(el)) return;
    $(msgSel).textContent = "";
    clearInvalid(fields);
    if (!S.connected) return;
    try { await whileBusy(el, fn); await refreshStatus(); } catch (e) { showError($(msgSel), e, fields); }
  });
}

async function wizardMode(id, mode, msgEl) {
  // The faceplates' guard too: one mode change of a loop at a time, from either place.
  if (S.modeBusy.has(id)) return;
  S.modeBusy.add(id);
  try {
    // From the modes now: what else changes depends on the other loop's.
    if (!(await freshStatus(msgEl))) return;
    if (!S.connected) throw new Error(LOST);
    if (!(await confirmModeChange(id, mode, msgEl))) return;
    await api("PUT", `/api/v1/loops/${id}/mode`, { mode });
  } finally {
    S.modeBusy.delete(id);
    if (S.snap) render();
  }
}

async function wizardSetpoint(id, sel) {
  await sendValue(id, "setpoint", $(sel));
}

wizardAction("#wiz-inner-sp-set", "#wiz-1-msg", () => wizardSetpoint("inner", "#wiz-inner-sp"), { value: $("#wiz-inner-sp") });
wizardAction("#wiz-inner-auto", "#wiz-1-msg", () => wizardMode("inner", "AUTO", $("#wiz-1-msg")));
wizardAction("#wiz-inner-id-on", "#wiz-1-msg", () => api("PUT", "/api/v1/loops/inner/identification", { enabled: true }));
wizardAction("#wiz-inner-id-off", "#wiz-1-msg", () => identificationOff("inner"));
wizardAction("#wiz-inner-id-reset", "#wiz-1-msg", () => resetIdentification("inner"));
wizardAction("#wiz-cas", "#wiz-2-msg", () => wizardMode("inner", "CAS", $("#wiz-2-msg")));
wizardAction("#wiz-outer-auto", "#wiz-2-msg", () => wizardMode("outer", "AUTO", $("#wiz-2-msg")));
wizardAction("#wiz-outer-id-on", "#wiz-2-msg", () => api("PUT", "/api/v1/loops/outer/identification", { enabled: true }));
wizardAction("#wiz-outer-id-off", "#wiz-2-msg", () => identificationOff("outer"));
wizardAction("#wiz-outer-id-reset", "#wiz-2-msg", () => resetIdentification("outer"));
wizardAction("#wiz-outer-sp-set", "#wiz-2-msg", () => wizardSetpoint("outer", "#wiz-outer-sp"), { value: $("#wiz-outer-sp") });

// The identification experiment: a PRBS on the loop's setpoint (POST / DELETE …/excitation).
const EXC_DEFAULT = { inner: { a: 1, minutes: 30 }, outer: { a: 0.5, minutes: 60 } };

function renderExcitation(id, s) {
  const x = s.excitation;
  const a = $(`#wiz-${id}-exc-a`), m = $(`#wiz-${id}-exc-minutes`);
  // Defaults in empty fields (after a reconnect too), never over what is being typed.
  // (A field holding what the browser cannot read as a number reads "" too: kept, to be refused.)
  if (a.value === "" && !a.validity.badInput && document.activeElement !== a) a.value = EXC_DEFAULT[id].a;
  if (m.value === "" && !m.validity.badInput && document.activeElement !== m) m.value = EXC_DEFAULT[id].minutes;
  const el = $(`#wiz-${id}-exc`);
  const why = excitationRefused(id, s);
  if (x && x.loop === id) {
    const left = Math.max(0, (x.ends_ms - s.t_ms) / 60000);
    el.textContent = `excitation running: ±${x.amplitude_pct} % around ${fmtSp(id, x.base_sp)} µm, ` +
      `level ${x.level > 0 ? "+" : "−"}, ${x.switches} switches, ${fmt(left, 1)} min left`;
  } else {
    el.textContent = x ? `excitation running on the ${x.loop} loop (${why})` : `no excitation running${why ? ` (to start one: ${why})` : ""}`;
  }
  // Offered only where the server would take it, saying why not (as the mode buttons do).
  const start = $(`#wiz-${id}-exc-start`), stop = $(`#wiz-${id}-exc-stop`);
  start.disabled = !S.connected || S.busy.has(start) || why !== null;
  start.title = why || "";
  stop.disabled = !S.connected || S.busy.has(stop) || !(x && x.loop === id);
}

/// Why the server would refuse an experiment on loop `id` now (its `start_excitation` checks, in
/// its order), or null.
function excitationRefused(id, s) {
  const l = s.loops[id];
  if (s.excitation) return `stop the ${s.excitation.loop} loop's experiment first`;
  if (l.mode !== "AUTO") return `the ${id} loop must be in AUTO`;
  if (l.ramp) return `wait for the setpoint ramp to ${fmt(l.ramp.target, 3)} µm`;
  if (s.algorithm === "pi") return "switch to GPC (the PI backup keeps identification frozen)";
  if (!l.model.identification) return "turn identification on";
  return null;
}

async function startExcitation(id) {
  const l = S.snap.loops[id];
  const amplitude_pct = numberFrom($(`#wiz-${id}-exc-a`), "the amplitude");
  const minutes = numberFrom($(`#wiz-${id}-exc-minutes`), "the duration");
  const sp = fmtSp(id, l.sp);
  const text = `${id} setpoint: PRBS ±${amplitude_pct} % around ${sp} µm for ${minutes} min ` +
    `(the setpoint returns to ${sp} µm at the end)`;
  if (!(await confirmChange(text))) return;
  await api("POST", `/api/v1/loops/${id}/excitation`, { amplitude_pct, duration_s: minutes * 60 });
}

/// The excitation's inputs by the API's field names.
const excFields = (id) => ({ amplitude_pct: $(`#wiz-${id}-exc-a`), duration_s: $(`#wiz-${id}-exc-minutes`) });
wizardAction("#wiz-inner-exc-start", "#wiz-1-msg", () => startExcitation("inner"), excFields("inner"));
/// Where an experiment's end takes loop `id`'s setpoint: "setpoint now → base µm (its base)".
const backToBase = (id, x) => `setpoint ${fmtSp(id, S.snap.loops[id].sp)} → ${fmtSp(id, x.base_sp)} µm (its base)`;

/// Stops the experiment, confirming where the setpoint goes back to (a step of up to 5 %).
async function stopExcitation(id) {
  const x = S.snap.excitation;
  const text = x && x.loop === id ? `stop the ${id} excitation: ${backToBase(id, x)}` : `stop the ${id} excitation`;
  if (!(await confirmChange(text))) return;
  await api("DELETE", `/api/v1/loops/${id}/excitation`);
}

/// Freezes the loop's identification. Asked first only while the loop's experiment runs: the
/// server ends it then, and its setpoint steps back to the base (as "Stop" would).
async function identificationOff(id) {
  const x = S.snap && S.snap.excitation;
  if (x && x.loop === id) {
    const text = `${id} loop identification off: the running excitation ends, ${backToBase(id, x)}`;
    if (!(await confirmChange(text))) return;
  }
  await api("PUT", `/api/v1/loops/${id}/identification`, { enabled: false });
}

/// Resets the identifier's covariance: the estimate adapts fast again, from where it is.
async function resetIdentification(id) {
  if (!(await confirmChange(`${id} loop identification: covariance reset (the estimate adapts fast again)`))) return;
  await api("PUT", `/api/v1/loops/${id}/identification`, { reset: true });
}

wizardAction("#wiz-inner-exc-stop", "#wiz-1-msg", () => stopExcitation("inner"));
wizardAction("#wiz-outer-exc-start", "#wiz-2-msg", () => startExcitation("outer"), excFields("outer"));
wizardAction("#wiz-outer-exc-stop", "#wiz-2-msg", () => stopExcitation("outer"));

function openTuning(id) {
  // Both forms for the loop chosen, as when it is picked in the selector.
  if ($("#tun-loop").value !== id) { $("#tun-loop").value = id; loadTuningForm(); loadModelForm(); }
  $('.tab[data-tab="tuning"]').click();
}
$("#wiz-inner-tune").addEventListener("click", () => openTuning("inner"));
$("#wiz-outer-tune").addEventListener("click", () => openTuning("outer"));

// ---------------------------------------------------------------- tuning

/// Fills the tuning form from `t` (the server's answer to a change), or from the snapshot.
function loadTuningForm(t) {
  if (!t) {
    // Not from a snapshot kept over a disconnect: the fresh one fills it on reconnecting.
    if (!S.snap || !S.connected) return;
    const l = S.snap.loops[$("#tun-loop").value];
    t = { ...l.tuning, out_min: l.out_min, out_max: l.out_max, out_rate_max: l.out_rate_max };
  }
  $("#tun-n1").value = t.n1; $("#tun-n2").value = t.n2; $("#tun-nu").value = t.nu;
  $("#tun-lambda").value = t.lambda; $("#tun-out-min").value = t.out_min; $("#tun-out-max").value = t.out_max;
  $("#tun-rate").value = t.out_rate_max;
  // What the form was filled with: an apply sends only what was edited from it, so a change
  // someone else made meanwhile to another field is not put back.
  S.tuningBase = { loop: $("#tun-loop").value, t: { n1: t.n1, n2: t.n2, nu: t.nu, lambda: t.lambda, out_min: t.out_min, out_max: t.out_max, out_rate_max: t.out_rate_max } };
  S.tuningLoaded = true;
  S.tuningEdited = false;
}
// An edit not yet applied is kept (a visit to another tab does not refill the form over it).
for (const el of $$("#tab-tuning input[id^=tun-]")) el.addEventListener("input", () => { S.tuningEdited = true; });
$("#tun-loop").addEventListener("change", () => { loadTuningForm(); loadModelForm(); });
$("#tun-reload").addEventListener("click", () => loadTuningForm());

/// The tuning form's inputs by the API's field names (the controller's own names for the
/// limits too).
function tuningFields() {
  return { n1: $("#tun-n1"), n2: $("#tun-n2"), nu: $("#tun-nu"), lambda: $("#tun-lambda"), out_min: $("#tun-out-min"), out_max: $("#tun-out-max"),
    out_rate_max: $("#tun-rate"), u_min: $("#tun-out-min"), u_max: $("#tun-out-max"), du_max: $("#tun-rate") };
}

function tuningForm() {
  const n = (sel, what) => numberFrom($(sel), what);
  // The horizons are sample counts: a fraction or a negative is refused here, by name.
  const whole = (sel, what) => {
    const v = n(sel, what);
    if (!Number.isInteger(v) || v < 1) throw inputError($(sel), `${what}: a whole number of samples, 1 or more`);
    return v;
  };
  return { n1: whole("#tun-n1", "N1"), n2: whole("#tun-n2", "N2"), nu: whole("#tun-nu", "Nu"), lambda: n("#tun-lambda", "λ"), out_min: n("#tun-out-min", "output min"), out_max: n("#tun-out-max", "output max"), out_rate_max: n("#tun-rate", "rate limit") };
}

const TUNING_NAMES = { n1: "N1", n2: "N2", nu: "Nu", lambda: "λ", out_min: "output min", out_max: "output max", out_rate_max: "rate limit" };

/// What an apply of `form` on loop `id` sends: the fields edited from what the form was filled
/// with (all of them if it was filled for another loop), and, for the confirmation, the fields
/// someone else changed since (`theirs`: they are left as they are now).
function tuningChange(id, form, live) {
  const base = S.tuningBase && S.tuningBase.loop === id ? S.tuningBase.t : null;
  const send = {}, theirs = [];
  for (const k of Object.keys(TUNING_NAMES)) {
    if (!base || form[k] !== base[k]) send[k] = form[k];
    else if (live[k] !== base[k]) theirs.push(`${TUNING_NAMES[k]} (now ${live[k]})`);
  }
  return { send, theirs };
}

/// Extra dead time the server tries for a margin (`control::robust::MAX_DELAY_MARGIN`).
const MAX_DELAY_MARGIN = 32;

/// Line seconds (or minutes) of `n` samples, in brackets; nothing without a sample time.
function samplesSecs(n, sampleS) {
  return sampleS > 0 ? ` (${n * sampleS >= 120 ? `${fmt(n * sampleS / 60, 1)} min` : `${Math.round(n * sampleS)} s`} of line time)` : "";
}

/// The margins of a loop (`POST /design`'s `robustness`, or a loop's live `margins`), each
/// marked when the server lists it in `below` (its `below_guideline`: short of the usual
/// guideline, judged as shown); `sampleS` turns samples into seconds of line time.
function marginItems(r, sampleS, below) {
  const weak = (name) => below.includes(name);
  if (!r.closed_loop_stable) return [{ text: `the closed loop is unstable with this model as the plant (largest pole |z| = ${fmt(r.pole_radius, 3)})`, weak: true }];
  const items = [];
  const hi = r.gain_margin, lo = r.gain_margin_low;
  const range = hi == null && lo == null ? "any gain (no limit found)"
    : hi == null ? `above ×${lo.toFixed(2)} the model's`
    : `${lo == null ? "up to " : `×${lo.toFixed(2)} … `}×${hi.toFixed(2)} the model's`;
  items.push({ text: `plant gain it stands: ${range}`, weak: weak("gain_margin") || weak("gain_margin_low") });
  if (r.phase_margin_deg != null) items.push({ text: `phase margin: ${r.phase_margin_deg.toFixed(1)}°`, weak: weak("phase_margin_deg") });
  else items.push({ text: "phase margin: — (the loop gain does not cross 1)", weak: false });
  const dm = r.delay_margin_samples;
  items.push(dm == null
    ? { text: `extra dead time it stands: at least ${MAX_DELAY_MARGIN} samples${samplesSecs(MAX_DELAY_MARGIN, sampleS)}`, weak: false }
    : { text: `extra dead time it stands: ${dm} sample${dm === 1 ? "" : "s"}${samplesSecs(dm, sampleS)}`, weak: weak("delay_margin_samples") });
  const m = r.modulus_margin;
  items.push({ text: `modulus margin: ${m.toFixed(2)} (disturbances amplified at most ×${(1 / m).toFixed(2)})`, weak: weak("modulus_margin") });
  items.push({ text: `slowest closed-loop pole: |z| = ${r.pole_radius.toFixed(3)}`, weak: false });
  return items;
}

/// A margin's name in `below_guideline`, as a faceplate says it.
const MARGIN_NAMES = {
  closed_loop_stable: "stability", gain_margin: "gain", gain_margin_low: "lower gain limit",
  phase_margin_deg: "phase", delay_margin_samples: "dead time", modulus_margin: "modulus",
};

/// A loop's live margins (`loops.*.margins`) in one line, and whether any is short of the
/// usual guideline.
function liveMarginsText(l) {
  const m = l.margins;
  if (!m) return { text: "— (not computed yet)", weak: false };
  const r = m.robustness, law = m.controller === "pi" ? "PI" : "GPC";
  if (!r.closed_loop_stable) return { text: `${law}: unstable on its model (largest pole |z| = ${fmt(r.pole_radius, 3)})`, weak: true };
  const parts = [];
  parts.push(r.gain_margin == null ? "gain: no limit" : `gain ×${r.gain_margin.toFixed(2)}`);
  if (r.gain_margin_low != null) parts.push(`not below ×${r.gain_margin_low.toFixed(2)}`);
  parts.push(r.phase_margin_deg == null ? "phase —" : `phase ${r.phase_margin_deg.toFixed(1)}°`);
  const dm = r.delay_margin_samples;
  parts.push(dm == null ? `dead time +${MAX_DELAY_MARGIN} samples or more` : `dead time +${dm} sample${dm === 1 ? "" : "s"}${samplesSecs(dm, l.sample_s)}`);
  parts.push(`modulus ${r.modulus_margin.toFixed(2)}`);
  const below = m.below_guideline.map((n) => MARGIN_NAMES[n] ?? n);
  return { text: `${law}: ${parts.join(" · ")}${below.length ? ` — below the usual guideline: ${below.join(", ")}` : ""}`, weak: below.length > 0 };
}

/// What ends a coverage on one side (`control::operating::Bound`), as a faceplate says it.
const BOUND_NAMES = { guideline: "guideline", setpoint_limit: "setpoint limit", speed_limit: "drum speed limit", model_limit: "longest model delay" };

/// The inner loop's coverage (`loops.inner.margins.coverage`) in one line, or why there is
/// none, and whether to mark it (short of the guideline at the point now).
function coverageText(m) {
  if (!m) return { text: "— (not computed yet)", weak: false };
  const c = m.coverage;
  if (!c) return { text: `— (${m.no_coverage ? m.no_coverage.message : "none"})`, weak: !!m.no_coverage && m.no_coverage.code === "short_here" };
  const end = (e) => `${fmt(e.thick_um, 0)} µm (${BOUND_NAMES[e.bound] ?? e.bound})`;
  const at = c.at, ma = c.model_at;
  // Where the model stands for another point (not adapting since), said: the range is judged
  // with the model moved from there.
  const moved = Math.abs(ma.thick_um - at.thick_um) > 0.005 * at.thick_um || Math.abs(ma.speed_m_per_min - at.speed_m_per_min) > 0.005 * at.speed_m_per_min
    ? ` · its model stands for ${fmt(ma.thick_um, 0)} µm at ${fmt(ma.speed_m_per_min, 1)} m/min` : "";
  return { text: `thick ${end(c.thinnest)} … ${end(c.thickest)} at this throughput · drum ${fmt(c.thinnest.speed_m_per_min, 1)} … ${fmt(c.thickest.speed_m_per_min, 1)} m/min${moved}`, weak: false };
}

/// A note for a thick-sheet setpoint with the inner loop `i` (its status): past a guideline
/// end of what its law covers now, its margins; past a model end, that they cannot be judged
/// there; past a drum speed end, the drum's limit; and a law already short of the guideline
/// at the point now. Empty inside, past a setpoint limit (which the server refuses), or with
/// no coverage to judge by.
function coverageWarning(thickUm, i) {
  const m = i.margins;
  if (!m) return "";
  const law = m.controller === "pi" ? "PI" : "GPC";
  const c = m.coverage;
  if (!c) {
    return m.no_coverage && m.no_coverage.code === "short_here"
      ? ` — Note: the inner loop's ${law} is already short of the usual margins guideline at the thickness made now (its model moved there from the point it stands for).`
      : "";
  }
  const e = thickUm < c.thinnest.thick_um - 0.5 ? c.thinnest : thickUm > c.thickest.thick_um + 0.5 ? c.thickest : null;
  if (!e || e.bound === "setpoint_limit") return "";
  if (e.bound === "speed_limit") {
    return ` — Note: at this throughput ${fmt(thickUm, 1)} µm needs the drum past its speed limit (${fmt(e.speed_m_per_min, 1)} m/min casts ${fmt(e.thick_um, 0)} µm): the inner loop will saturate there.`;
  }
  if (e.bound === "model_limit") {
    return ` — Note: at this throughput the drum → gauge 1 delay at ${fmt(thickUm, 1)} µm is longer than a model may have: the inner loop's margins cannot be judged there.`;
  }
  const adapt = i.model && i.model.identification
    ? "until its model adapts to the new speed (check the tuning first)"
    : "and with identification frozen its model will not adapt (check the tuning first)";
  return ` — Note: at this throughput the inner loop's ${law} keeps the usual margins guideline only ${e === c.thickest ? "up" : "down"} to ${fmt(e.thick_um, 0)} µm thick; at ${fmt(thickUm, 1)} µm it falls short of it, ${adapt}; the outer loop is not judged here.`;
}

function showMargins(sel, r, sampleS, below) {
  const ul = $(sel);
  ul.replaceChildren(...marginItems(r, sampleS, below).map(({ text, weak }) => {
    const li = document.createElement("li");
    li.textContent = weak ? `${text} — below the usual guideline` : text;
    if (weak) li.className = "weak";
    return li;
  }));
}

$("#tun-preview").addEventListener("click", async () => {
  $("#tun-msg").textContent = "";
  for (const sel of ["#tun-margins", "#tun-pi-margins"]) $(sel).replaceChildren();
  $("#tun-pi-head").textContent = "";
  $("#tun-covers").textContent = "";
  $("#tun-covers").className = "muted";
  const fields = tuningFields();
  clearInvalid(fields);
  const l = S.snap.loops[$("#tun-loop").value];
  try {
    const t = tuningForm();
    // The PI backup on the same model beside it, as it stands now (SIMC from the model in use
    // when the cascade last switched to PI).
    const pi = l.pi && Number.isFinite(l.pi.kc) && l.pi.kc !== 0 && l.sample_s > 0 ? { kc: l.pi.kc, ti_s: l.pi.ti_s, period_s: l.sample_s } : undefined;
    // The inner loop: the thick-sheet range this tuning would cover where the loop runs now.
    const op = $("#tun-loop").value === "inner" && l.margins ? l.margins.operating : null;
    // The drum's speed limits as the form has them: a retune of them is previewed too.
    const coverage = op && op.model_at ? { at: op.at, model_at: op.model_at, transport_m: op.transport_m, sample_s: l.sample_s, thick_um: [l.sp_min, l.sp_max], speed_m_per_min: [t.out_min, t.out_max] } : undefined;
    const d = await api("POST", "/api/v1/design", { a: l.model.a, b: l.model.b, delay: l.model.delay, n1: t.n1, n2: t.n2, nu: t.nu, lambda: t.lambda, alpha: l.tuning.alpha || 0, samples: 40, pi, coverage });
    showMargins("#tun-margins", d.robustness, l.sample_s, d.below_guideline);
    if (coverage) {
      const cv = coverageText(d);
      $("#tun-covers").textContent = `This tuning covers: ${cv.text}`;
      $("#tun-covers").className = cv.weak ? "muted weak" : "muted";
    } else if (op) {
      $("#tun-covers").textContent = `This tuning covers: — (${l.margins.no_coverage ? l.margins.no_coverage.message : "the point the model stands for is not known yet"})`;
    }
    if (d.pi) {
      $("#tun-pi-head").textContent = `The PI backup's tuning held now on the same model (Kc ${fmt(l.pi.kc, 3)}, τI ${fmt(l.pi.ti_s, 0)} s; a switch to PI derives it again from the model in use), for comparison:`;
      showMargins("#tun-pi-margins", d.pi.robustness, l.sample_s, d.pi.below_guideline);
    }
    const y = d.closed_loop.y, u = d.closed_loop.u;
    const data = [y.map((_, k) => k), y.map(() => 1), y, u];
    const el = $("#tun-chart");
    if (S.tunChart) S.tunChart.destroy();
    S.tunChart = new uPlot({ width: Math.max(300, el.clientWidth || 800), height: 260, scales: { x: { time: false }, u: {} },
      series: [{ label: "sample" }, { label: "setpoint", stroke: "#555", dash: [6, 4] }, { label: "predicted PV (%)", stroke: "#1a1a1a", width: 1.5 }, { label: "input (%)", stroke: "#2a5db0", scale: "u" }],
      axes: [{}, {}, { scale: "u", side: 1, grid: { show: false } }] }, data, el);
    if (d.closed_loop.diverged_at != null) $("#tun-msg").textContent = `the closed loop diverges: the preview stops at sample ${d.closed_loop.diverged_at}`;
  } catch (e) { showError($("#tun-msg"), e, fields); }
});

$("#tun-apply").addEventListener("click", async () => {
  $("#tun-msg").textContent = "";
  const id = $("#tun-loop").value;
  const l = S.snap.loops[id];
  const fields = tuningFields();
  clearInvalid(fields);
  let t;
  try { t = tuningForm(); } catch (e) { showError($("#tun-msg"), e); return; }
  const u = LOOP_TEXT[id].outUnit;
  const live = { ...l.tuning, out_min: l.out_min, out_max: l.out_max, out_rate_max: l.out_rate_max };
  const { send, theirs } = tuningChange(id, t, live);
  const keys = Object.keys(send);
  if (keys.length === 0) { $("#tun-msg").textContent = "nothing to apply: the form is as it was loaded (Reload shows what is live)"; return; }
  const unit = (k) => (k.startsWith("out_") ? (k === "out_rate_max" ? ` ${u}/sample` : ` ${u}`) : "");
  let text = `${id} tuning: ${keys.map((k) => `${TUNING_NAMES[k]} ${live[k]}→${send[k]}${unit(k)}`).join(", ")}`;
  if (theirs.length) text += `; changed by someone since this form was loaded, and kept as it is: ${theirs.join(", ")}`;
  if (!(await confirmChange(text))) return;
  // The form shows the server's answer: a status refresh already in flight may predate the change.
  await whileBusy($("#tun-apply"), async () => {
    try { loadTuningForm(await api("PUT", `/api/v1/loops/${id}/tuning`, send)); await refreshStatus(); }
    catch (e) { showError($("#tun-msg"), e, fields); }
  });
});

// ---------------------------------------------------------------- model (load one identified offline)

/// Fills the model form from `m` (the server's answer to a load), or from the snapshot.
function loadModelForm(m) {
  if (!m) {
    if (!S.snap || !S.connected) return;
    m = S.snap.loops[$("#tun-loop").value].model;
  }
  $("#mdl-a").value = m.a.join(", "); $("#mdl-b").value = m.b.join(", "); $("#mdl-d").value = m.delay;
  S.modelLoaded = true;
}
$("#mdl-reload").addEventListener("click", () => loadModelForm());

function renderModelNow(s) {
  const m = s.loops[$("#tun-loop").value].model;
  $("#mdl-now").textContent = `in use: ${modelText(m)}`;
  if (!S.modelLoaded) loadModelForm();
}

/// A list of numbers separated by spaces, ", " or ";"; refuses anything else (a decimal comma
/// too), naming the polynomial.
function coefficients(input, what) {
  // "0,2" is a decimal comma as often as two coefficients: refused, never guessed.
  // (Not "0.3,0.2" or "1,-0.8": a point in either number, or a sign, says it is a list.)
  const comma = input.value.match(/(?<![0-9.])[0-9]+,[0-9]+(?![0-9.])/);
  if (comma) throw inputError(input, `${what}: "${comma[0]}": write decimals with a point, and separate coefficients with a space or ", "`);
  const parts = input.value.split(/[\s,;]+/).filter((p) => p !== "");
  if (!parts.length) throw inputError(input, `enter the coefficients of ${what}`);
  return parts.map((p) => {
    const v = DECIMAL.test(p) ? Number(p) : NaN;
    if (!Number.isFinite(v)) throw inputError(input, `${what}: "${p}" is not a number`);
    return v;
  });
}

/// The model form's inputs by the API's field names.
const modelFields = () => ({ a: $("#mdl-a"), b: $("#mdl-b"), delay: $("#mdl-d") });

$("#mdl-preview").addEventListener("click", async () => {
  $("#mdl-msg").textContent = "";
  const fields = modelFields();
  clearInvalid(fields);
  if (!haveSnap("#mdl-msg")) return;
  const l = S.snap.loops[$("#tun-loop").value];
  try {
    const a = coefficients($("#mdl-a"), "A"), b = coefficients($("#mdl-b"), "B");
    const n2 = Math.max(l.tuning.n2, l.model.delay + 20);
    const [now, next] = await Promise.all([
      api("POST", "/api/v1/design", { a: l.model.a, b: l.model.b, delay: l.model.delay, n1: 1, n2, nu: 1, lambda: 1, samples: 2 }),
      api("POST", "/api/v1/design", { a, b, delay: l.model.delay, n1: 1, n2, nu: 1, lambda: 1, samples: 2 }),
    ]);
    const g0 = [0, ...now.step_response], g1 = [0, ...next.step_response];
    const el = $("#mdl-chart");
    if (S.mdlChart) S.mdlChart.destroy();
    S.mdlChart = new uPlot({ width: Math.max(300, el.clientWidth || 800), height: 240, scales: { x: { time: false } },
      series: [{ label: "sample" }, { label: "in use (%/%)", stroke: "#777", dash: [6, 4] }, { label: "entered (%/%)", stroke: "#1a1a1a", width: 1.5 }] },
      [g1.map((_, k) => k), g0, g1], el);
  } catch (e) { showError($("#mdl-msg"), e, fields); }
});

$("#mdl-load").addEventListener("click", async () => {
  $("#mdl-msg").textContent = "";
  const fields = modelFields();
  clearInvalid(fields);
  const id = $("#tun-loop").value;
  if (!(await freshStatus($("#mdl-msg")))) return;
  if (!haveSnap("#mdl-msg")) return;
  const m = S.snap.loops[id].model;
  let a, b;
  try { a = coefficients($("#mdl-a"), "A"); b = coefficients($("#mdl-b"), "B"); } catch (e) { showError($("#mdl-msg"), e); return; }
  const text = `${id} model: A [${coefList(m.a)}] → [${a.join(", ")}], B [${coefList(m.b)}] → [${b.join(", ")}]` +
    (S.snap.algorithm === "pi" ? " (the PI backup is re-tuned from it)" : "") +
    (m.identification ? ". Identification is running: it moves on from this model (freeze it to keep the model as loaded)." : "");
  if (!S.connected) { $("#mdl-msg").textContent = LOST; return; }
  if (!(await confirmChange(text))) return;
  await whileBusy($("#mdl-load"), async () => {
    try { loadModelForm(await api("PUT", `/api/v1/loops/${id}/model`, { a, b })); await refreshStatus(); }
    catch (e) { showError($("#mdl-msg"), e, fields); }
  });
});

function predictionText(p) {
  return p ? `predicts ${p.horizon} samples ahead with ${fmt(p.rms_pct, 3)} % RMS error (no change: ${fmt(p.hold_rms_pct, 3)} %, ${p.count} predictions)` : "no prediction could be checked";
}

// Both models on the last third of the period, which the identification did not see.
function holdoutText(h) {
  if (!h) return "too few samples to check on data not fitted to (needs 60 measured)";
  return `on data not fitted to (the last ${h.measured} measured samples, from ${iso(h.from)}):\n` +
    `identified before it: gain ${fmt(h.identified.gain, 3)}` + (h.passed_checks ? "" : " · refused by the loop's checks") +
    `\n  ${predictionText(h.identified.prediction)}\n` +
    `in use:\n  ${predictionText(h.in_use_prediction)}`;
}

function clearIdentified() {
  S.identified = null;
  $("#mdl-id-result").textContent = "";
  $("#mdl-id-use").disabled = true;
}

$("#mdl-id-run").addEventListener("click", async () => {
  const btn = $("#mdl-id-run");
  if (S.busy.has(btn)) return;
  $("#mdl-msg").textContent = "";
  const fields = { from: $("#mdl-id-period"), to: $("#mdl-id-period") };
  clearInvalid(fields);
  clearIdentified();
  if (!haveSnap("#mdl-msg")) return;
  const id = $("#tun-loop").value;
  const to = S.snap.t_ms + 1, span = Number($("#mdl-id-period").value) * 1000;
  // One run at a time: an older answer cannot overwrite a newer one (off over a reconnect too).
  await whileBusy(btn, async () => {
    try {
      // Up to a week of history: given longer than other requests.
      const r = await api("POST", `/api/v1/loops/${id}/identify`, { from: iso(to - span), to: iso(to) }, 2 * API_TIMEOUT_MS);
      const m = r.identified;
      S.identified = { loop: id, a: m.a, b: m.b };
      $("#mdl-id-use").disabled = !S.connected;
      $("#mdl-id-result").textContent =
        `${id} loop, ${r.measured} of ${r.samples} samples measured, ${r.updates} updates, β ${betaText(r.forgetting_factor)}\n` +
        `identified: A = [${coefList(m.a)}]  B = [${coefList(m.b)}]  gain ${fmt(m.gain, 3)}` +
        (r.passed_checks ? " · passes the loop's checks" : ` · refused by the loop's checks: ${r.rejection}`) + `\n  ${predictionText(m.prediction)}\n` +
        `in use:     gain ${fmt(r.in_use.gain, 3)}\n  ${predictionText(r.in_use.prediction)}\n` +
        "(scored on the data it was fitted to, which flatters it)\n" + holdoutText(r.holdout);
    } catch (e) { showError($("#mdl-msg"), e, fields); }
  });
});

$("#mdl-id-use").addEventListener("click", () => {
  const m = S.identified;
  if (!m || !S.snap) return;
  if ($("#tun-loop").value !== m.loop) { $("#tun-loop").value = m.loop; loadTuningForm(); }
  loadModelForm({ a: m.a, b: m.b, delay: S.snap.loops[m.loop].model.delay });
});

// ---------------------------------------------------------------- controller (GPC / PI backup)

const ALGO_NAME = { gpc: "GPC", pi: "PI backup" };
function otherAlgorithm(a) { return a === "gpc" ? "pi" : "gpc"; }

function renderAlgorithm(s) {
  $("#algo-now").textContent = ALGO_NAME[s.algorithm] || s.algorithm;
  $("#algo-switch").textContent = `Switch to ${ALGO_NAME[otherAlgorithm(s.algorithm)]}…`;
  const rows = ["inner", "outer"].map((id) => {
    const l = s.loops[id];
    const t = l.tuning;
    const pi = s.algorithm === "pi" ? `Kc ${fmt(l.pi.kc, 3)} · τI ${fmt(l.pi.ti_s, 0)} s` : "tuned at the switch";
    return `<tr><td>${id}</td><td>N1 ${t.n1} · N2 ${t.n2} · Nu ${t.nu} · λ ${t.lambda}</td><td>${pi}</td><td>${escapeHtml(perfText(l))}</td></tr>`;
  });
  $("#algo-table tbody").innerHTML = rows.join("");
}

$("#algo-switch").addEventListener("click", async () => {
  $("#algo-msg").textContent = "";
  // From the server's state now, not the last render: someone else may have switched.
  if (!(await freshStatus($("#algo-msg")))) return;
  const from = S.snap.algorithm, to = otherAlgorithm(from);
  const text = `Controller of both loops: ${ALGO_NAME[from]} → ${ALGO_NAME[to]}` +
    (to === "pi" ? " (identification will be frozen; a running excitation ends)" : " (on the models last identified; identification runs again as before the PI)");
  if (!S.connected) { $("#algo-msg").textContent = LOST; return; }
  if (!(await confirmChange(text))) return;
  await whileBusy($("#algo-switch"), async () => {
    try { await api("PUT", "/api/v1/algorithm", { algorithm: to }); await refreshStatus(); }
    catch (e) { showError($("#algo-msg"), e); }
  });
});

// ---------------------------------------------------------------- CD profile

/// The latest scan of each gauge (on a new connection): what came while disconnected is not
/// to be had again, so the waterfall marks the gap (addProfile).
async function loadProfiles() {
  try {
    const p = await api("GET", "/api/v1/profile");
    for (const g of ["thick", "thin"]) if (p[g]) addProfile({ ...p[g], gauge: g }, true);
  } catch (_) { /* live profiles still arrive */ }
}

function onProfile(msg) { addProfile(msg, false); }

/// Puts a scan on top of its gauge's waterfall. One more than one and a half loop periods after
/// the last shown, where scans were missed (the first after the socket was (re)synchronised, or
/// a gauge that sent none while samples kept coming), or any before it (another server's line
/// time), gets a gap row between them, so the waterfall never shows scans apart in time as
/// neighbours. (Scans of one tick share its time, and a stalled tick's come together after a
/// jump, with no sample between: all were received.) A `fetched` scan the live socket has
/// brought already, or newer ones, is dropped; a live one replaces the fetched copy of itself.
function addProfile(msg, fetched) {
  const list = S.profiles[msg.gauge];
  if (!list) return;
  if (!fetched && list[0] && list[0].fetched && list[0].t_ms === msg.t_ms) list.shift();
  const last = list[0];
  if (last && fetched && msg.t_ms <= last.t_ms) return;
  const period = linePeriodMs();
  const missed = last && msg.t_ms - last.t_ms > 1.5 * period &&
    (S.profileResync[msg.gauge] || (S.lastSampleT !== null && S.lastSampleT > last.t_ms + 0.5 * period));
  if (last && (missed || msg.t_ms < last.t_ms)) {
    list.unshift({ gap: true, t_ms: last.t_ms, until_ms: msg.t_ms });
  }
  S.profileResync[msg.gauge] = false;
  list.unshift(fetched ? { ...msg, fetched: true } : msg);
  list.length = Math.min(list.length, 120);
  if (S.tab === "profile") drawProfile(msg.gauge);
}

/// The loop period in line time (ms): the history's clock.
function linePeriodMs() {
  return S.snap && S.snap.timing && S.snap.speedup > 0 ? S.snap.timing.period_s * S.snap.speedup * 1000 : 15000;
}

function drawProfile(gauge) {
  const list = S.profiles[gauge];
  const cv = $(`#cd-${gauge}`);
  if (!list.length) return;
  const lanes = list[0].lanes_um.length;
  const rows = Math.min(list.length, 120);
  cv.width = lanes; cv.height = 120;
  const ctx = cv.getContext("2d");
  const img = ctx.createImageData(lanes, 120);
  for (let r = 0; r < rows; r++) {
    if (list[r].gap) {
      // Scans not received: a red row, unlike any thickness.
      for (let c = 0; c < lanes; c++) img.data.set([190, 40, 40, 255], 4 * (r * lanes + c));
      continue;
    }
    const p = list[r].lanes_um;
    const vals = p.filter((v) => v !== null);
    const mean = vals.reduce((a, b) => a + b, 0) / Math.max(1, vals.length);
    for (let c = 0; c < lanes; c++) {
      const i = 4 * (r * lanes + c);
      if (p[c] == null) { img.data[i] = img.data[i + 1] = img.data[i + 2] = 128; img.data[i + 3] = 255; continue; }
      const dev = Math.max(-1, Math.min(1, (p[c] - mean) / mean / 0.05));
      // Neutral grey at the mean; thicker towards dark, thinner towards light.
      const g = Math.round(170 - 110 * dev);
      img.data[i] = g; img.data[i + 1] = g; img.data[i + 2] = Math.min(255, g + 30 * Math.abs(dev)); img.data[i + 3] = 255;
    }
  }
  ctx.putImageData(img, 0, 0);
  const p = list[0].lanes_um.filter((v) => v !== null);
  const gaps = list.slice(0, rows).filter((x) => x.gap).length;
  $(`#cd-${gauge}-last`).textContent = (p.length
    ? `latest scan ${iso(list[0].t_ms)}: min ${fmt(Math.min(...p), 2)} · max ${fmt(Math.max(...p), 2)} µm over ${lanes} lanes`
    : "latest scan: no valid lane") + (gaps ? ` · ${gaps} gap${gaps > 1 ? "s" : ""} (scans not received)` : "");
}

// ---------------------------------------------------------------- production report

/// An empty report: none shown for a period that has none.
function clearReport() {
  // An answer still on its way is for what was asked before: dropped.
  S.repToken += 1;
  S.report = null;
  for (const id of ["#rep-table", "#rep-grades", "#rep-notes"]) $(`${id} tbody`).innerHTML = "";
  $("#rep-other").textContent = "";
}

$("#rep-print").addEventListener("click", () => window.print());
// What a printed page says of itself: when, by whom, at which line time (the period is in the
// report's own lines).
window.addEventListener("beforeprint", () => {
  $("#rep-printed").textContent = `filmline production report · printed ${iso(Date.now())} by ` +
    `${S.me ? S.me.username : "—"} · line time ${S.snap ? iso(S.snap.t_ms) : "—"}`;
});

async function loadReport() {
  $("#rep-msg").textContent = "";
  if (!S.snap) return;
  S.repAsked = true;
  // A period of the operator's (RFC 3339, UTC: a shift, one grade's run), or the last so long.
  const own = $("#rep-period").value === "period";
  $("#rep-span").hidden = !own;
  const [from, to] = [$("#rep-from"), $("#rep-to")];
  for (const el of [from, to]) el.removeAttribute("aria-invalid");
  let q;
  if (own) {
    const blank = [from, to].find((el) => !el.value.trim());
    if (blank) {
      clearReport();
      showError($("#rep-msg"), inputError(blank, `${blank === from ? "from" : "to"}: a time such as 2026-12-21T06:00:00Z (UTC)`));
      return;
    }
    // Every time on this page is UTC: one written without its zone (a shift start typed as
    // "2026-12-21 06:00") is read as UTC, as shown; one with a zone as written.
    const utc = (el) => {
      const t = el.value.trim();
      const m = /^(\d{4}-\d{2}-\d{2})[T ](\d{2}:\d{2})(:\d{2}(\.\d+)?)?$/.exec(t);
      return m ? `${m[1]}T${m[2]}${m[3] || ":00"}Z` : t;
    };
    q = `from=${encodeURIComponent(utc(from))}&to=${encodeURIComponent(utc(to))}`;
  } else {
    const span = Number($("#rep-period").value) * 1000;
    const end = S.snap.t_ms + 1;
    q = `from=${encodeURIComponent(iso(end - span))}&to=${encodeURIComponent(iso(end))}`;
  }
  // Each load has its token: a slower answer for a period chosen before does not replace it.
  const token = (S.repToken += 1);
  let r;
  // Up to a week of history: given longer than other requests.
  try { r = await api("GET", `/api/v1/report?${q}`, undefined, 2 * API_TIMEOUT_MS); } catch (e) {
    if (token !== S.repToken) return;
    // Not left looking like this period's report: emptied, and said why.
    clearReport();
    showError($("#rep-msg"), e, own ? { from, to } : {});
    return;
  }
  if (token !== S.repToken) return;
  S.report = r;
  // A sheet with no good sample in the period has no KPIs (not perfect ones).
  const row = (name, f) =>
    `<tr><td>${name}</td><td>${r.thin.samples ? f(r.thin) : "—"}</td><td>${r.thick.samples ? f(r.thick) : "—"}</td></tr>`;
  $("#rep-table tbody").innerHTML = [
    row("within ±1 %", (k) => `${fmt(100 * k.within_1pct, 2)} %`),
    row("2σ", (k) => `${fmt(k.two_sigma_pct, 3)} %`),
    row("mean error", (k) => `${fmt(k.mean_err_pct, 3)} %`),
    row("worst deviation", (k) => `${fmt(k.max_dev_pct, 2)} %`),
    row("IAE", (k) => `${fmt(k.iae, 0)} µm·s`),
    `<tr><td>samples counted (good measurement)</td><td>${r.thin.samples}</td><td>${r.thick.samples}</td></tr>`,
  ].join("");
  const pct = (x) => `${fmt(100 * x, 1)} %`;
  const m = r.modes;
  const kinds = Object.entries(r.events.by_kind).map(([k, n]) => `${k} ${n}`).join(", ") || "none";
  $("#rep-other").textContent =
    `${iso(Date.parse(r.from))} … ${iso(Date.parse(r.to))} · ${r.samples} control samples\n` +
    `cascade closed ${pct(r.cascade_closed)} · inner MAN ${pct(m.inner.MAN)} AUTO ${pct(m.inner.AUTO)} CAS ${pct(m.inner.CAS)} · outer MAN ${pct(m.outer.MAN)} AUTO ${pct(m.outer.AUTO)}\n` +
    `drum-speed travel ${fmt(r.speed_travel_m_per_min, 2)} m/min · events: ${kinds} · refused requests ${r.events.rejected}`;
  // A loop without a good sample in the run has no KPI, not a 0 %.
  const within = (k) => (k.samples ? `${fmt(100 * k.within_1pct, 2)} %` : "—");
  $("#rep-grades tbody").innerHTML = r.grades.length
    ? r.grades.map((g) => `<tr><td>${escapeHtml(g.name)}</td><td>${iso(Date.parse(g.from))}</td><td>${iso(Date.parse(g.to))}</td><td>${fmt(g.hours, 2)}${g.logged_hours < g.hours - 0.005 ? ` (${fmt(g.logged_hours, 2)} logged)` : ""}</td>` +
        `<td>${within(g.thin)}</td><td>${g.thin.samples ? `${fmt(g.thin.two_sigma_pct, 3)} %` : "—"}</td><td>${within(g.thick)}</td><td>${g.samples}</td>` +
        `<td><button type="button" class="small" data-from="${escapeHtml(g.from)}" data-to="${escapeHtml(g.to)}">Report this run</button></td></tr>`).join("")
    : '<tr><td colspan="9" class="muted">no product grade was in force in this period</td></tr>';
  // A grade's run as the report's period.
  for (const b of $$("#rep-grades button[data-from]")) {
    b.addEventListener("click", () => {
      $("#rep-period").value = "period";
      $("#rep-from").value = b.dataset.from; $("#rep-to").value = b.dataset.to;
      loadReport();
    });
  }
  $("#rep-notes tbody").innerHTML = r.notes.length
    ? r.notes.map((n) => `<tr><td>${escapeHtml(n.time)}</td><td>${escapeHtml(n.user || "")}</td><td class="text">${escapeHtml(n.text)}</td></tr>`).join("") +
      (r.events.by_kind.note > r.notes.length ? `<tr><td colspan="3" class="muted">the first ${r.notes.length} of ${r.events.by_kind.note} notes</td></tr>` : "")
    : '<tr><td colspan="3" class="muted">no notes in this period</td></tr>';
}
$("#rep-period").addEventListener("change", () => {
  // A period of one's own starts as the last shift, to be edited.
  if ($("#rep-period").value === "period" && S.snap && !$("#rep-from").value && !$("#rep-to").value) {
    $("#rep-from").value = iso(S.snap.t_ms - 8 * 3600 * 1000); $("#rep-to").value = iso(S.snap.t_ms);
  }
  loadReport();
});
for (const el of [$("#rep-from"), $("#rep-to")]) el.addEventListener("keydown", (ev) => { if (ev.key === "Enter") loadReport(); });
$("#rep-refresh").addEventListener("click", loadReport);

// ---------------------------------------------------------------- product grades

function gradeText(g) {
  return `thin ${g.thin_um} µm, thick ${g.thick_um} µm, ${g.ramp_per_min ? `ramp ${g.ramp_per_min} µm/min` : "at once"}`;
}

function renderGrade(s) {
  const g = s.grade;
  let note = "";
  if (g && S.grades) {
    // The list may have changed since it was applied: what runs is the applied copy.
    const row = S.grades.find((x) => x.name === g.name);
    if (!row) note = " · deleted from the list since";
    else if (row.thin_um !== g.thin_um || row.thick_um !== g.thick_um || row.ramp_per_min !== g.ramp_per_min) note = " · edited since";
  }
  $("#grade-now").textContent = g
    ? `${g.name} (${gradeText(g)}), applied by ${g.by} at ${iso(g.applied_ms)}${note}`
    : "none";
  // Refused by the server while an experiment moves a setpoint: said, not confirmed and refused.
  const apply = $("#grade-apply");
  apply.disabled = !S.connected || S.busy.has(apply) || !(S.grades && S.grades.length) || s.excitation !== null;
  apply.title = s.excitation ? `the ${s.excitation.loop} loop's identification experiment runs: stop it before applying a grade` : "";
}

/// Reloads the grade list; `msg`, when given, replaces the grades' message (a reload because
/// someone saved a grade, or a visit to the tab, leaves an error the operator is reading).
async function loadGrades(msg) {
  if (msg !== undefined) $("#grade-msg").textContent = msg;
  // The error of a load older than the list shown is not news.
  try { await freshGrades(); } catch (e) { if (!e.stale) showError($("#grade-msg"), e); }
}

/// The grade list as the server has it now (what a save or an apply is confirmed on), shown too
/// unless the answer to a load asked after it has been: two quick saves leave the newer list.
async function freshGrades() {
  const token = (S.gradesToken += 1);
  let grades;
  try {
    grades = await api("GET", "/api/v1/grades");
  } catch (e) {
    e.stale = token < S.gradesShown;
    throw e;
  }
  if (token > S.gradesShown) {
    S.gradesShown = token;
    S.grades = grades;
    renderGradeList();
  }
  return grades;
}

/// The grade select and the engineers' table, from `S.grades`; a Delete in flight stays off.
function renderGradeList() {
  const sel = $("#grade-select"), was = sel.value;
  sel.innerHTML = S.grades.map((g) => `<option value="${escapeHtml(g.name)}">${escapeHtml(g.name)}</option>`).join("");
  if (S.grades.some((g) => g.name === was)) sel.value = was;
  if (S.snap) renderGrade(S.snap);
  const off = (name) => (S.connected && !S.deleting.has(`grade:${name}`) ? "" : " disabled");
  $("#grades-table tbody").innerHTML = S.grades.map((g) =>
    `<tr><td>${escapeHtml(g.name)}</td><td>${g.thin_um}</td><td>${g.thick_um}</td><td>${g.ramp_per_min ?? "step"}</td>` +
    `<td>${escapeHtml(g.description)}</td><td>${escapeHtml(g.updated)} by ${escapeHtml(g.updated_by)}</td>` +
    `<td><button type="button" class="small" data-edit="${escapeHtml(g.name)}"${S.connected ? "" : " disabled"}>Edit</button> ` +
    `<button type="button" class="small" data-del="${escapeHtml(g.name)}"${off(g.name)}>Delete…</button></td></tr>`).join("");
}

/// Deletes what a table's Delete… button names, once: the button stays off while the request
/// runs, in the rows redrawn meanwhile too (`S.deleting`), and a second click sends nothing.
async function deleteOnce(btn, key, question, path, reload) {
  if (S.deleting.has(key)) return;
  if (!(await confirmChange(question))) return;
  if (S.deleting.has(key)) return; // (a second dialog confirmed while the first was sent)
  S.deleting.add(key);
  btn.disabled = true;
  let msg = "";
  try { await api("DELETE", path); } catch (e) { if (!voided(e)) msg = errorText(e); }
  finally { S.deleting.delete(key); }
  // Redrawn either way (the list of the session now: its Delete is not left off).
  await reload(msg);
}

/// What applying `g` will do, from the modes now (the server decides again at the apply).
function gradeEffect(g, s) {
  const o = s.loops.outer, i = s.loops.inner;
  const outer = o.mode === "AUTO" && g.ramp_per_min
    ? `thin film → ${g.thin_um} µm along a ramp at ${g.ramp_per_min} µm/min`
    : o.mode === "AUTO"
      ? `thin-film setpoint ${fmt(o.sp, 2)} → ${g.thin_um} µm at once`
      : `thin-film setpoint ${fmt(o.sp, 2)} → ${g.thin_um} µm, used when the outer loop goes to AUTO`;
  const inner = i.mode === "CAS" && o.mode === "MAN"
    ? `outer output (the thick-sheet setpoint, CAS) ${fmt(o.out, 1)} → ${g.thick_um} µm at its rate limit`
    : i.mode === "CAS"
    ? "the thick sheet follows the outer loop (CAS)"
    : i.mode === "AUTO" && g.ramp_per_min
      ? `thick sheet → ${g.thick_um} µm along a ramp at ${fmt(g.ramp_per_min * g.thick_um / g.thin_um, 2)} µm/min`
      : `thick-sheet setpoint ${fmt(i.sp, 1)} → ${g.thick_um} µm at once`;
  return `${outer}; ${inner}${coverageWarning(g.thick_um, i)}`;
}

$("#grade-apply").addEventListener("click", () => { if (!S.busy.has($("#grade-apply"))) whileBusy($("#grade-apply"), applyGrade); });

async function applyGrade() {
  $("#grade-msg").textContent = "";
  const fields = { name: $("#grade-select") };
  clearInvalid(fields);
  if (!haveSnap("#grade-msg")) return;
  // From the server's state now: the grade as stored and the modes decide what it does (and
  // the server refuses it if the grade is saved again before the apply).
  const name = $("#grade-select").value;
  if (!(await freshStatus($("#grade-msg")))) return;
  let list;
  try { list = await freshGrades(); } catch (e) { showError($("#grade-msg"), e); return; }
  const g = list.find((x) => x.name === name);
  if (!g) { $("#grade-msg").textContent = `grade ${name} is no longer in the list`; return; }
  const now = S.snap.grade ? S.snap.grade.name : "no grade";
  // The modes the dialog's text is worked out from, taken with it: the status goes on
  // updating while the dialog is open, and a mode changed meanwhile must refuse the apply.
  const modes = { outer: S.snap.loops.outer.mode, inner: S.snap.loops.inner.mode };
  if (!S.connected) { $("#grade-msg").textContent = LOST; return; }
  if (!(await confirmChange(`Grade ${now} → ${g.name} (${gradeText(g)}): ${gradeEffect(g, S.snap)}`))) return;
  try {
    // What was confirmed, and the modes it was worked out from.
    const confirmed = { thin_um: g.thin_um, thick_um: g.thick_um, ramp_per_min: g.ramp_per_min, modes };
    await api("POST", `/api/v1/grades/${encodeURIComponent(g.name)}/apply`, { confirmed });
    await refreshStatus();
  } catch (e) { showError($("#grade-msg"), e, fields); }
}

$("#grades-table").addEventListener("click", async (ev) => {
  const d = ev.target.dataset || {};
  if (d.edit) {
    const g = S.grades.find((x) => x.name === d.edit);
    if (!g) return;
    $("#grade-name").value = g.name; $("#grade-thin").value = g.thin_um; $("#grade-thick").value = g.thick_um;
    $("#grade-ramp").value = g.ramp_per_min ?? ""; $("#grade-desc").value = g.description;
    return;
  }
  if (d.del) await deleteOnce(ev.target, `grade:${d.del}`, `Delete grade ${d.del}?`, `/api/v1/grades/${encodeURIComponent(d.del)}`, loadGrades);
});

// Locked from the click to the answer (the list is read and the save confirmed in between): a
// double click is one save.
$("#grade-save").addEventListener("click", () => { if (!S.busy.has($("#grade-save"))) whileBusy($("#grade-save"), saveGrade); });

async function saveGrade() {
  $("#grade-msg").textContent = "";
  const fields = { name: $("#grade-name"), thin_um: $("#grade-thin"), thick_um: $("#grade-thick"), ramp_per_min: $("#grade-ramp"), description: $("#grade-desc") };
  clearInvalid(fields);
  const name = $("#grade-name").value.trim();
  let body;
  try {
    body = { thin_um: numberFrom($("#grade-thin"), "the thin setpoint"), description: $("#grade-desc").value };
    if ($("#grade-thick").value.trim() !== "") body.thick_um = numberFrom($("#grade-thick"), "the thick setpoint");
    if ($("#grade-ramp").value.trim() !== "") body.ramp_per_min = numberFrom($("#grade-ramp"), "the ramp rate");
  } catch (e) { showError($("#grade-msg"), e); return; }
  if (name === "") { showError($("#grade-msg"), inputError($("#grade-name"), "name: enter the grade's name")); return; }
  let list;
  try { list = await freshGrades(); } catch (e) { showError($("#grade-msg"), e); return; }
  const was = list.find((g) => g.name === name);
  const thick = body.thick_um === undefined ? "thin × nominal stretch" : `${body.thick_um} µm`;
  const ramp = body.ramp_per_min === undefined ? "at once" : `ramp ${body.ramp_per_min} µm/min`;
  const what = `thin ${body.thin_um} µm, thick ${thick}, ${ramp}`;
  if (!S.connected) { $("#grade-msg").textContent = LOST; return; }
  if (!(await confirmChange(was ? `Replace grade ${name}: ${gradeText(was)} → ${what}?` : `Save grade ${name}: ${what}?`))) return;
  try {
    await api("PUT", `/api/v1/grades/${encodeURIComponent(name)}`, body);
    for (const id of ["#grade-name", "#grade-thin", "#grade-thick", "#grade-ramp", "#grade-desc"]) $(id).value = "";
    await loadGrades();
  } catch (e) { showError($("#grade-msg"), e, fields); }
}

// ---------------------------------------------------------------- users (admin) and one's own password


/// Reloads the user list (an answer asked before a newer one's is not shown over it).
async function loadUsers(msg = "") {
  const token = (S.usersToken += 1);
  $("#user-msg").textContent = msg;
  try {
    const users = await api("GET", "/api/v1/users");
    if (token !== S.usersToken) return;
    $("#users-table tbody").innerHTML = users.map((u) => {
      const off = S.connected && !S.deleting.has(`user:${u.name}`) ? "" : " disabled";
      const del = u.name === S.me.username
        ? '<span class="muted">you</span>'
        : `<button type="button" class="small" data-del="${escapeHtml(u.name)}"${off}>Delete…</button>`;
      return `<tr><td>${escapeHtml(u.name)}</td><td>${escapeHtml(u.role)}</td><td>${escapeHtml(u.created)}</td><td>${u.sessions}</td><td>${del}</td></tr>`;
    }).join("");
  } catch (e) { if (token === S.usersToken && !voided(e)) $("#user-msg").textContent = errorText(e); }
}

$("#users-table").addEventListener("click", async (ev) => {
  const name = ev.target.dataset && ev.target.dataset.del;
  if (!name) return;
  await deleteOnce(ev.target, `user:${name}`, `Delete user ${name}? Their sessions end at once.`, `/api/v1/users/${encodeURIComponent(name)}`, loadUsers);
});

$("#user-save").addEventListener("click", () => { if (!S.busy.has($("#user-save"))) whileBusy($("#user-save"), saveUser); });

async function saveUser() {
  $("#user-msg").textContent = "";
  const fields = { name: $("#user-name"), role: $("#user-role"), password: $("#user-pass") };
  clearInvalid(fields);
  const name = $("#user-name").value.trim(), role = $("#user-role").value, password = $("#user-pass").value;
  if (!(await confirmChange(`Save user ${name} as ${role}? If ${name} exists, it gets this role and password and its sessions end.`))) return;
  try {
    await api("POST", "/api/v1/users", { name, role, password });
    $("#user-name").value = ""; $("#user-pass").value = "";
    await loadUsers();
  } catch (e) { showError($("#user-msg"), e, fields); }
}

function clearPasswordFields() {
  for (const id of ["#pw-current", "#pw-new", "#pw-repeat"]) { $(id).value = ""; $(id).removeAttribute("aria-invalid"); }
}

$("#pw-btn").addEventListener("click", () => {
  clearPasswordFields();
  $("#pw-msg").textContent = ""; $("#pw-done").textContent = "";
  $("#pw-dialog").showModal();
});
$("#pw-cancel").addEventListener("click", () => $("#pw-dialog").close());
$("#pw-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const btn = $("#pw-ok");
  // Enter in a field submits too: not a second time while the first is on its way.
  if (S.busy.has(btn)) return;
  $("#pw-msg").textContent = ""; $("#pw-done").textContent = "";
  const fields = { current: $("#pw-current"), new: $("#pw-new") };
  clearInvalid(fields);
  $("#pw-repeat").removeAttribute("aria-invalid");
  const current = $("#pw-current").value, next = $("#pw-new").value;
  if (next !== $("#pw-repeat").value) { showError($("#pw-msg"), inputError($("#pw-repeat"), "the two new passwords differ")); return; }
  await whileBusy(btn, async () => {
    try {
      await api("PUT", "/api/v1/auth/password", { current, new: next });
      clearPasswordFields();
      $("#pw-done").textContent = "password changed; your other sessions have ended";
    } catch (e) { showError($("#pw-msg"), e, fields); }
  });
});

// ---------------------------------------------------------------- tabs

function showTab(name) {
  S.tab = name;
  for (const x of $$(".tab")) {
    x.classList.toggle("active", x.dataset.tab === name);
    x.setAttribute("aria-selected", String(x.dataset.tab === name));
  }
  for (const p of $$(".tab-page")) p.hidden = p.id !== `tab-${name}`;
  if (name === "trends") loadTrends();
  if (name === "profile") { drawProfile("thick"); drawProfile("thin"); }
  if (name === "alarms") loadEvents();
  // Refilled with the tuning in force (another engineer's change too), but not over an edit not
  // yet applied, which survives a look at another tab: "Reload current" fills it again.
  if (name === "tuning" && !S.tuningEdited) loadTuningForm();
  if (name === "report") loadReport();
  if (name === "wizard") stepResponseDue();
  if (name === "users") loadUsers();
  if (name === "overview") loadGrades();
}
for (const b of $$(".tab")) b.addEventListener("click", () => showTab(b.dataset.tab));

window.filmline = S; // for tests and curious engineers
boot();

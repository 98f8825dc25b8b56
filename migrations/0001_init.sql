-- filmline historian. Times are milliseconds since the Unix epoch (line time).

-- Every sample of every tag, keyed for the trend query (tag, time).
CREATE TABLE samples (
    tag   TEXT    NOT NULL,
    t_ms  INTEGER NOT NULL,
    value REAL    NOT NULL,
    PRIMARY KEY (tag, t_ms)
) WITHOUT ROWID;

-- Rollups: per tag and bucket start, count / min / max / sum, so long-range trends stay fast.
CREATE TABLE samples_1m (
    tag  TEXT    NOT NULL,
    t_ms INTEGER NOT NULL,
    n    INTEGER NOT NULL,
    vmin REAL    NOT NULL,
    vmax REAL    NOT NULL,
    vsum REAL    NOT NULL,
    PRIMARY KEY (tag, t_ms)
) WITHOUT ROWID;

CREATE TABLE samples_1h (
    tag  TEXT    NOT NULL,
    t_ms INTEGER NOT NULL,
    n    INTEGER NOT NULL,
    vmin REAL    NOT NULL,
    vmax REAL    NOT NULL,
    vsum REAL    NOT NULL,
    PRIMARY KEY (tag, t_ms)
) WITHOUT ROWID;

-- The audit trail and system events: operator actions with user, old → new and result
-- (rejections too), mode changes, measurement quality, alarms.
CREATE TABLE events (
    id      INTEGER PRIMARY KEY AUTOINCREMENT,
    t_ms    INTEGER NOT NULL,
    kind    TEXT    NOT NULL,
    user    TEXT,
    action  TEXT,
    old     TEXT,
    new     TEXT,
    result  TEXT,
    message TEXT    NOT NULL
);
CREATE INDEX events_by_time ON events (t_ms);
CREATE INDEX events_by_kind ON events (kind, t_ms);

-- The control state (modes, setpoints, tuning, models with covariance), one row, replaced on change.
CREATE TABLE control_state (
    id   INTEGER PRIMARY KEY CHECK (id = 1),
    t_ms INTEGER NOT NULL,
    json TEXT    NOT NULL
);

CREATE TABLE users (
    name       TEXT PRIMARY KEY,
    role       TEXT    NOT NULL,
    hash       TEXT    NOT NULL,
    created_ms INTEGER NOT NULL
);

CREATE TABLE sessions (
    token_hash TEXT PRIMARY KEY,
    user       TEXT    NOT NULL REFERENCES users (name) ON DELETE CASCADE,
    role       TEXT    NOT NULL,
    expires_ms INTEGER NOT NULL
);

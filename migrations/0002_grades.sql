-- Product grades: the setpoints of one film grade, applied by an operator in one step
-- (POST /grades/{name}/apply). Thicknesses in µm; the ramp is the thin-film rate (µm/min),
-- NULL for a step.
CREATE TABLE grades (
    name            TEXT PRIMARY KEY,
    thin_um         REAL    NOT NULL,
    thick_um        REAL    NOT NULL,
    ramp_um_per_min REAL,
    description     TEXT    NOT NULL DEFAULT '',
    updated_by      TEXT    NOT NULL,
    updated_ms      INTEGER NOT NULL
);

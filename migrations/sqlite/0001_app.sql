-- preflab's app schema (issue 5). Same version numbers in migrations/sqlite and
-- migrations/postgres; the text differs only in id columns (INTEGER PRIMARY KEY vs BIGSERIAL).
-- Rules from rust-stack.md §4.2: no bool columns (BIGINT 0/1), times as epoch-ms BIGINT,
-- JSON as TEXT, every integer BIGINT.

CREATE TABLE users (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    role TEXT NOT NULL CHECK (role IN ('admin', 'researcher', 'annotator')),
    password_hash TEXT,
    -- Annotators join one project through an invite; external_id is the crowd platform's
    -- worker id (e.g. Prolific's PROLIFIC_PID), unique per invite.
    project_id BIGINT,
    invite_id BIGINT,
    external_id TEXT,
    created_ms BIGINT NOT NULL,
    UNIQUE (invite_id, external_id)
);

CREATE TABLE sessions (
    token_hash TEXT PRIMARY KEY,
    user_id BIGINT NOT NULL REFERENCES users (id),
    csrf TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    expires_ms BIGINT NOT NULL
);

-- One-time sign-in links (the admin link printed at start).
CREATE TABLE signin_links (
    token_hash TEXT PRIMARY KEY,
    user_id BIGINT NOT NULL REFERENCES users (id),
    expires_ms BIGINT NOT NULL,
    used_ms BIGINT
);

CREATE TABLE api_tokens (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    user_id BIGINT NOT NULL REFERENCES users (id),
    name TEXT NOT NULL,
    token_hash TEXT NOT NULL UNIQUE,
    created_ms BIGINT NOT NULL,
    revoked_ms BIGINT
);

CREATE TABLE datasets (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    -- Relative to the data dir; the app never joins a request's text onto a path.
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    format TEXT NOT NULL,
    env TEXT,
    rows_count BIGINT NOT NULL,
    episodes BIGINT NOT NULL,
    created_ms BIGINT NOT NULL
);

CREATE TABLE projects (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('preparing', 'ready', 'failed')),
    dataset_id BIGINT REFERENCES datasets (id),
    env TEXT,
    instructions TEXT NOT NULL,
    segment_len BIGINT NOT NULL,
    sampler TEXT NOT NULL,
    labels_per_pair BIGINT NOT NULL,
    gold_share DOUBLE PRECISION NOT NULL,
    repeat_share DOUBLE PRECISION NOT NULL,
    practice_pairs BIGINT NOT NULL,
    lease_ms BIGINT NOT NULL,
    completion_code TEXT NOT NULL,
    created_by BIGINT REFERENCES users (id),
    created_ms BIGINT NOT NULL
);

CREATE TABLE invites (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    name TEXT NOT NULL,
    token_hash TEXT NOT NULL UNIQUE,
    created_ms BIGINT NOT NULL,
    revoked_ms BIGINT
);

-- kind: 'query' (crowd work, k labels), 'gold' (known answer, every annotator), 'practice'
-- (known answer, shown first with feedback), 'repeat' (a query shown again, swapped, to the
-- annotators who labeled repeat_of, for consistency).
CREATE TABLE pairs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    kind TEXT NOT NULL CHECK (kind IN ('query', 'gold', 'practice', 'repeat')),
    a_start BIGINT NOT NULL,
    a_len BIGINT NOT NULL,
    b_start BIGINT NOT NULL,
    b_len BIGINT NOT NULL,
    gold_y DOUBLE PRECISION,
    gold_source TEXT,
    repeat_of BIGINT REFERENCES pairs (id),
    created_ms BIGINT NOT NULL
);
CREATE INDEX pairs_project_kind ON pairs (project_id, kind, id);

-- A pair shown to an annotator. A query pair has labels_per_pair slots; UNIQUE (pair_id, slot)
-- is what keeps a pair from being handed out beyond k, whatever the concurrency. Other kinds
-- have no slot (NULLs are distinct in UNIQUE on both databases). A lease becomes 'labeled'
-- when its label arrives in time; an expired one can be taken over by another annotator.
CREATE TABLE leases (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    pair_id BIGINT NOT NULL REFERENCES pairs (id),
    project_id BIGINT NOT NULL,
    annotator_id BIGINT NOT NULL REFERENCES users (id),
    slot BIGINT,
    state TEXT NOT NULL CHECK (state IN ('leased', 'labeled')),
    shown TEXT NOT NULL CHECK (shown IN ('a_left', 'b_left')),
    leased_ms BIGINT NOT NULL,
    expires_ms BIGINT NOT NULL,
    UNIQUE (pair_id, slot),
    UNIQUE (pair_id, annotator_id)
);
CREATE INDEX leases_annotator ON leases (annotator_id, state);

-- Human work. One label per annotator and pair, one per idempotency key: both enforced here.
CREATE TABLE labels (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    pair_id BIGINT NOT NULL REFERENCES pairs (id),
    annotator_id BIGINT NOT NULL REFERENCES users (id),
    y DOUBLE PRECISION,
    skip_reason TEXT,
    shown TEXT NOT NULL CHECK (shown IN ('a_left', 'b_left')),
    response_ms BIGINT NOT NULL,
    idempotency_key TEXT NOT NULL,
    late BIGINT NOT NULL,
    created_ms BIGINT NOT NULL,
    UNIQUE (pair_id, annotator_id),
    UNIQUE (annotator_id, idempotency_key),
    CHECK ((y IS NULL) <> (skip_reason IS NULL))
);
CREATE INDEX labels_project ON labels (project_id, created_ms);

-- Every change to a label after it was stored (undo, import, edit), with the row as it was.
CREATE TABLE label_audit (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    label_id BIGINT NOT NULL,
    project_id BIGINT NOT NULL,
    actor_id BIGINT,
    action TEXT NOT NULL,
    before_json TEXT,
    after_json TEXT,
    at_ms BIGINT NOT NULL
);

-- Long work (dataset generation, upload validation, pair building; training later), claimed
-- by workers with a lease so that a crashed worker's job is taken up again (rust-stack.md §5.2).
CREATE TABLE jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    project_id BIGINT,
    payload_json TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    attempts BIGINT NOT NULL,
    max_attempts BIGINT NOT NULL,
    worker_id TEXT,
    lease_until_ms BIGINT,
    cancel_requested BIGINT NOT NULL,
    progress_json TEXT,
    result_json TEXT,
    error TEXT,
    created_ms BIGINT NOT NULL,
    started_ms BIGINT,
    finished_ms BIGINT
);
CREATE INDEX jobs_status ON jobs (status, id);

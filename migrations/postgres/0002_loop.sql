-- The loop inside the app (issue 10): reward versions, relabeled datasets, policy runs and
-- their evaluations, each made by a job. Same version in migrations/postgres; the text
-- differs only in id columns. An artifact row is written when its job has made the files,
-- and carries the job's id (UNIQUE), so a job that is run again after a crash finds the row
-- it already wrote instead of adding a second one.

-- Retrain the reward every N new crowd labels (0: only on demand), and how several labels of
-- one pair become one target (mean, majority, reliability-weighted).
ALTER TABLE projects ADD COLUMN retrain_every BIGINT NOT NULL DEFAULT 0;
ALTER TABLE projects ADD COLUMN aggregation TEXT NOT NULL DEFAULT 'mean';
-- Which sampler chose a query pair (`uniform`, `disagreement@v2`, ...); NULL before this.
ALTER TABLE pairs ADD COLUMN sampler TEXT;

CREATE TABLE reward_versions (
    id BIGSERIAL PRIMARY KEY,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    -- 1, 2, ... per project.
    version BIGINT NOT NULL,
    job_id BIGINT NOT NULL UNIQUE,
    -- The version a fine-tune continued; NULL when trained from scratch.
    parent_id BIGINT REFERENCES reward_versions (id),
    mode TEXT NOT NULL CHECK (mode IN ('scratch', 'fine-tune')),
    -- The model folder, relative to the data dir; labels.jsonl inside is the label set.
    path TEXT NOT NULL,
    -- Crowd labels in the set (skips and practice left out) and the pairs they aggregate to.
    label_count BIGINT NOT NULL,
    pair_count BIGINT NOT NULL,
    labels_sha256 TEXT NOT NULL,
    aggregation TEXT NOT NULL,
    heldout_accuracy DOUBLE PRECISION,
    heldout_pairs BIGINT NOT NULL,
    train_accuracy DOUBLE PRECISION NOT NULL,
    seconds DOUBLE PRECISION NOT NULL,
    created_ms BIGINT NOT NULL,
    UNIQUE (project_id, version)
);

CREATE TABLE relabels (
    id BIGSERIAL PRIMARY KEY,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    reward_version_id BIGINT NOT NULL REFERENCES reward_versions (id),
    job_id BIGINT NOT NULL UNIQUE,
    normalization TEXT NOT NULL,
    -- The D4RL file, relative to the data dir.
    path TEXT NOT NULL,
    rows_count BIGINT NOT NULL,
    pearson DOUBLE PRECISION,
    created_ms BIGINT NOT NULL
);

-- A policy run: made with its job in one transaction, so it is never without one.
CREATE TABLE runs (
    id BIGSERIAL PRIMARY KEY,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    -- The relabeled dataset it learns from; NULL for an oracle run on the true reward.
    relabel_id BIGINT REFERENCES relabels (id),
    algo TEXT NOT NULL,
    name TEXT NOT NULL,
    -- The pipeline's TrainSpec, paths relative to the data dir.
    spec_json TEXT NOT NULL,
    -- The run folder, relative to the data dir.
    path TEXT NOT NULL,
    job_id BIGINT,
    -- The RunSummary once finished.
    summary_json TEXT,
    created_by BIGINT REFERENCES users (id),
    created_ms BIGINT NOT NULL
);
CREATE INDEX runs_project ON runs (project_id, id);

CREATE TABLE evaluations (
    id BIGSERIAL PRIMARY KEY,
    run_id BIGINT NOT NULL REFERENCES runs (id),
    project_id BIGINT NOT NULL REFERENCES projects (id),
    episodes BIGINT NOT NULL,
    seed BIGINT NOT NULL,
    best BIGINT NOT NULL,
    -- The MCAP folder (episode-NNNN.mcap, index.json), relative to the data dir.
    path TEXT NOT NULL,
    job_id BIGINT,
    report_json TEXT,
    created_ms BIGINT NOT NULL
);
CREATE INDEX evaluations_run ON evaluations (run_id, id);

-- At most one queued reward retraining per project: labels arriving while one waits are in
-- it anyway. A partial unique index makes "queue unless queued" race-free on both databases.
CREATE UNIQUE INDEX jobs_one_queued_retrain ON jobs (project_id, kind) WHERE status = 'queued' AND kind = 'train_reward';
CREATE INDEX jobs_project ON jobs (project_id, id);

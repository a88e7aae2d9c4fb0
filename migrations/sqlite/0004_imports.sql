-- Issue 14: label imports run as jobs. A file is stored, then read and written in short
-- batches, so an import of 650k lines neither times out nor holds the only writer that
-- annotators' labels need. Its pairs carry the import's id, and its labels count only once
-- the import is 'done' (all-or-nothing); a failed one's rows are deleted. The same file
-- (by SHA-256) is imported into a project once, unless that import failed.
CREATE TABLE label_imports (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    project_id BIGINT NOT NULL REFERENCES projects (id),
    actor_id BIGINT NOT NULL REFERENCES users (id),
    sha256 TEXT NOT NULL,
    -- The name the researcher gave the file (shown on the page), and where it waits, relative
    -- to the data dir, until the job has read it.
    file_name TEXT NOT NULL,
    path TEXT NOT NULL,
    bytes BIGINT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('queued', 'running', 'done', 'failed')),
    job_id BIGINT,
    -- Lines in the file, once read; labels written so far.
    total BIGINT,
    imported BIGINT NOT NULL DEFAULT 0,
    error TEXT,
    created_ms BIGINT NOT NULL,
    finished_ms BIGINT
);
CREATE UNIQUE INDEX label_imports_once ON label_imports (project_id, sha256) WHERE state <> 'failed';
-- An imported pair's import and line in the file (the batch writes find their rows by it).
ALTER TABLE pairs ADD COLUMN import_id BIGINT REFERENCES label_imports (id);
ALTER TABLE pairs ADD COLUMN import_line BIGINT;
CREATE INDEX pairs_import ON pairs (import_id, import_line) WHERE import_id IS NOT NULL;
-- The annotators' queue scans the project's own pairs only: 150k imported (already labeled)
-- pairs are not walked through to find an open one.
CREATE INDEX pairs_queue ON pairs (project_id, kind, id) WHERE import_id IS NULL;

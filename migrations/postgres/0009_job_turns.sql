-- When a job (re)entered the queue: a training run that gives its turn to another project's
-- goes behind it (issue 23: one long run held back every other project's runs).
ALTER TABLE jobs ADD COLUMN queued_ms BIGINT NOT NULL DEFAULT 0;
UPDATE jobs SET queued_ms = created_ms;

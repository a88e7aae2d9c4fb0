-- Issue 11: pairs a researcher queued on purpose ("label here" on the reward-bias map) are
-- served before the rest of the queue.
ALTER TABLE pairs ADD COLUMN priority INTEGER NOT NULL DEFAULT 0;
CREATE INDEX pairs_priority ON pairs (project_id, priority) WHERE priority > 0;

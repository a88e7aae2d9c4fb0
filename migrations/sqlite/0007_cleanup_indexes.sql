-- Deleting a pair checks the foreign keys that point at it: without an index on
-- pairs.repeat_of each deleted pair read every pair of the table, so cleaning up a failed
-- 22k-pair import took minutes and held the writer (issue 23). The audit rows of an import
-- are found by their label.
CREATE INDEX pairs_repeat_of ON pairs (repeat_of);
CREATE INDEX label_audit_label ON label_audit (label_id);

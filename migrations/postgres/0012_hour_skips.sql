-- Skips per hour (issue 38): the dashboard's labels-per-hour chart counted skips as labels, so
-- its bars summed to more than "Crowd labels". Each hour's rows now hold their skips too, in
-- the writing connection's shard as the labels are, kept by a trigger of its own.
ALTER TABLE hour_tallies ADD COLUMN skips BIGINT NOT NULL DEFAULT 0;

INSERT INTO hour_tallies AS t (project_id, kind, import_key, hour, labels, skips, shard)
SELECT l.project_id, p.kind, COALESCE(p.import_id, 0), l.created_ms / 3600000, 0, COUNT(*), 0
FROM labels l JOIN pairs p ON p.id = l.pair_id
WHERE l.y IS NULL
GROUP BY l.project_id, p.kind, p.import_id, l.created_ms / 3600000
ON CONFLICT (project_id, kind, import_key, hour, shard) DO UPDATE SET skips = EXCLUDED.skips;

CREATE FUNCTION labels_hour_skips() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    r labels%ROWTYPE;
    s BIGINT;
BEGIN
    IF TG_OP = 'INSERT' THEN r := NEW; s := 1; ELSE r := OLD; s := -1; END IF;
    IF r.y IS NOT NULL THEN RETURN NULL; END IF;
    INSERT INTO hour_tallies AS t (project_id, kind, import_key, hour, labels, skips, shard)
    SELECT r.project_id, p.kind, COALESCE(p.import_id, 0), r.created_ms / 3600000, 0, s, pg_backend_pid() % 16
    FROM pairs p WHERE p.id = r.pair_id
    ON CONFLICT (project_id, kind, import_key, hour, shard) DO UPDATE SET skips = t.skips + EXCLUDED.skips;
    RETURN NULL;
END $$;
CREATE TRIGGER labels_hour_skips AFTER INSERT OR DELETE ON labels FOR EACH ROW EXECUTE FUNCTION labels_hour_skips();

-- Skips per hour (issue 38): the dashboard's labels-per-hour chart counted skips as labels, so
-- its bars summed to more than "Crowd labels". Each hour's row now holds its skips too, kept by
-- a trigger of its own (an upsert, so it does not matter which of the two fires first).
ALTER TABLE hour_tallies ADD COLUMN skips BIGINT NOT NULL DEFAULT 0;

INSERT INTO hour_tallies (project_id, kind, import_key, hour, labels, skips)
SELECT l.project_id, p.kind, COALESCE(p.import_id, 0), l.created_ms / 3600000, 0, COUNT(*)
FROM labels l JOIN pairs p ON p.id = l.pair_id
WHERE l.y IS NULL
GROUP BY l.project_id, p.kind, p.import_id, l.created_ms / 3600000
ON CONFLICT (project_id, kind, import_key, hour) DO UPDATE SET skips = excluded.skips;

CREATE TRIGGER labels_hour_skips_insert AFTER INSERT ON labels WHEN NEW.y IS NULL BEGIN
    INSERT INTO hour_tallies (project_id, kind, import_key, hour, labels, skips)
    SELECT NEW.project_id, p.kind, COALESCE(p.import_id, 0), NEW.created_ms / 3600000, 0, 1
    FROM pairs p WHERE p.id = NEW.pair_id
    ON CONFLICT (project_id, kind, import_key, hour) DO UPDATE SET skips = skips + 1;
END;

CREATE TRIGGER labels_hour_skips_delete AFTER DELETE ON labels WHEN OLD.y IS NULL BEGIN
    UPDATE hour_tallies SET skips = skips - 1
    WHERE project_id = OLD.project_id AND hour = OLD.created_ms / 3600000
      AND (kind, import_key) = (SELECT p.kind, COALESCE(p.import_id, 0) FROM pairs p WHERE p.id = OLD.pair_id);
END;

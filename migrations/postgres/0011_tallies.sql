-- Issue 37: views with bounded cost. The label browser and the dashboard used to read every
-- label of a project per request (3.4 s at 100k labels, and 8 viewers stalled the server).
-- These tallies are kept by triggers as labels are stored and taken back, so a view reads a
-- few rows per annotator, per kind and per vote count, and the browser pages in SQL. Every
-- row carries the import it came from (`import_key`, 0 for the crowd's): an import's labels
-- count only once it is 'done', so readers filter on that, as `store::labels::COUNTED` does.
-- Labels are never updated in place (an undo deletes, a cancelled import deletes), so insert
-- and delete triggers are the whole of it. A label's side is read in stored order, the way
-- `Choice::of` reads it: y < 0.5 is A, y > 0.5 is B, 0.5 is equal, no y is a skip.

-- One row per labeled pair: its answers by side.
CREATE TABLE pair_tallies (
    pair_id BIGINT PRIMARY KEY,
    project_id BIGINT NOT NULL,
    kind TEXT NOT NULL,
    import_key BIGINT NOT NULL,
    n_a BIGINT NOT NULL,
    n_b BIGINT NOT NULL,
    n_eq BIGINT NOT NULL,
    n_skip BIGINT NOT NULL
);
CREATE INDEX pair_tallies_browse ON pair_tallies (project_id, pair_id);
CREATE INDEX pair_tallies_kind ON pair_tallies (project_id, kind, pair_id);

-- vote_tallies and hour_tallies are each a handful of rows that every crowd label changes.
-- On PostgreSQL, where submits commit in parallel, one row per count would make every submit
-- wait for the one before it to commit (its row lock is held until then), so each connection
-- writes its own shard (`pg_backend_pid() % 16`, deltas of either sign) and readers sum the
-- shards. SQLite has one writer, so it keeps one row (no shard column).

-- Sums over the pairs of one kind that hold m votes (skips are not votes): what Fleiss'
-- kappa (pairs with exactly k votes), Krippendorff's alpha (m >= 2), complete pairs (m >= k)
-- and the browser's agreement counts need, without visiting a pair.
CREATE TABLE vote_tallies (
    project_id BIGINT NOT NULL,
    kind TEXT NOT NULL,
    import_key BIGINT NOT NULL,
    m BIGINT NOT NULL,
    items BIGINT NOT NULL,
    unanimous BIGINT NOT NULL,
    sa BIGINT NOT NULL,
    sb BIGINT NOT NULL,
    se BIGINT NOT NULL,
    saa BIGINT NOT NULL,
    sbb BIGINT NOT NULL,
    see BIGINT NOT NULL,
    sab BIGINT NOT NULL,
    sae BIGINT NOT NULL,
    sbe BIGINT NOT NULL,
    shard BIGINT NOT NULL DEFAULT 0,
    PRIMARY KEY (project_id, kind, import_key, m, shard)
);

-- Per annotator and kind: labels (skips included), skips, late ones, decided ones (y 0 or 1)
-- and of those the ones that picked the left side; the first and last stored (an undo does
-- not move them back: the span is of labels stored, undone ones included).
CREATE TABLE annotator_tallies (
    project_id BIGINT NOT NULL,
    annotator_id BIGINT NOT NULL,
    kind TEXT NOT NULL,
    import_key BIGINT NOT NULL,
    labels BIGINT NOT NULL,
    skips BIGINT NOT NULL,
    late BIGINT NOT NULL,
    decided BIGINT NOT NULL,
    left_picks BIGINT NOT NULL,
    first_ms BIGINT NOT NULL,
    last_ms BIGINT NOT NULL,
    PRIMARY KEY (project_id, annotator_id, kind, import_key)
);

-- Labels per hour (epoch ms / 3,600,000) and kind: the dashboard's last 24 hours.
CREATE TABLE hour_tallies (
    project_id BIGINT NOT NULL,
    kind TEXT NOT NULL,
    import_key BIGINT NOT NULL,
    hour BIGINT NOT NULL,
    labels BIGINT NOT NULL,
    shard BIGINT NOT NULL DEFAULT 0,
    PRIMARY KEY (project_id, kind, import_key, hour, shard)
);

-- A reward version's members' mean P(B > A) and its spread on each pair labeled when it was
-- trained, computed once by the job that made it; the browser's model filters read these.
CREATE TABLE pair_scores (
    version_id BIGINT NOT NULL REFERENCES reward_versions (id),
    pair_id BIGINT NOT NULL,
    p_mean DOUBLE PRECISION NOT NULL,
    p_sd DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (version_id, pair_id)
);
CREATE INDEX pair_scores_spread ON pair_scores (version_id, p_sd);

-- The median response time per annotator walks this index; the annotator filter finds a
-- person's pairs by it.
CREATE INDEX labels_annotator ON labels (project_id, annotator_id, response_ms);

-- What is there already.
INSERT INTO pair_tallies (pair_id, project_id, kind, import_key, n_a, n_b, n_eq, n_skip)
SELECT l.pair_id, l.project_id, p.kind, COALESCE(p.import_id, 0),
       SUM(CASE WHEN l.y < 0.5 THEN 1 ELSE 0 END), SUM(CASE WHEN l.y > 0.5 THEN 1 ELSE 0 END),
       SUM(CASE WHEN l.y = 0.5 THEN 1 ELSE 0 END), SUM(CASE WHEN l.y IS NULL THEN 1 ELSE 0 END)
FROM labels l JOIN pairs p ON p.id = l.pair_id
GROUP BY l.pair_id, l.project_id, p.kind, p.import_id;

INSERT INTO vote_tallies (project_id, kind, import_key, m, items, unanimous, sa, sb, se, saa, sbb, see, sab, sae, sbe)
SELECT project_id, kind, import_key, n_a + n_b + n_eq, COUNT(*),
       SUM(CASE WHEN n_a + n_b + n_eq >= 2 AND (n_a = n_a + n_b + n_eq OR n_b = n_a + n_b + n_eq OR n_eq = n_a + n_b + n_eq) THEN 1 ELSE 0 END),
       SUM(n_a), SUM(n_b), SUM(n_eq), SUM(n_a * n_a), SUM(n_b * n_b), SUM(n_eq * n_eq),
       SUM(n_a * n_b), SUM(n_a * n_eq), SUM(n_b * n_eq)
FROM pair_tallies
GROUP BY project_id, kind, import_key, n_a + n_b + n_eq;

INSERT INTO annotator_tallies (project_id, annotator_id, kind, import_key, labels, skips, late, decided, left_picks, first_ms, last_ms)
SELECT l.project_id, l.annotator_id, p.kind, COALESCE(p.import_id, 0), COUNT(*),
       SUM(CASE WHEN l.y IS NULL THEN 1 ELSE 0 END), SUM(l.late),
       SUM(CASE WHEN l.y = 0 OR l.y = 1 THEN 1 ELSE 0 END),
       SUM(CASE WHEN (l.y = 0 AND l.shown = 'a_left') OR (l.y = 1 AND l.shown = 'b_left') THEN 1 ELSE 0 END),
       MIN(l.created_ms), MAX(l.created_ms)
FROM labels l JOIN pairs p ON p.id = l.pair_id
GROUP BY l.project_id, l.annotator_id, p.kind, p.import_id;

INSERT INTO hour_tallies (project_id, kind, import_key, hour, labels)
SELECT l.project_id, p.kind, COALESCE(p.import_id, 0), l.created_ms / 3600000, COUNT(*)
FROM labels l JOIN pairs p ON p.id = l.pair_id
GROUP BY l.project_id, p.kind, p.import_id, l.created_ms / 3600000;

-- Kept from here on (SQLite writes the same as trigger bodies; PostgreSQL as functions).
CREATE FUNCTION labels_tally() RETURNS trigger LANGUAGE plpgsql AS $$
DECLARE
    r labels%ROWTYPE;
    s BIGINT;
    k TEXT;
    ik BIGINT;
    is_a BIGINT; is_b BIGINT; is_eq BIGINT; is_skip BIGINT; is_decided BIGINT; is_left BIGINT;
BEGIN
    IF TG_OP = 'INSERT' THEN r := NEW; s := 1; ELSE r := OLD; s := -1; END IF;
    SELECT p.kind, COALESCE(p.import_id, 0) INTO k, ik FROM pairs p WHERE p.id = r.pair_id;
    is_a := CASE WHEN r.y < 0.5 THEN 1 ELSE 0 END;
    is_b := CASE WHEN r.y > 0.5 THEN 1 ELSE 0 END;
    is_eq := CASE WHEN r.y = 0.5 THEN 1 ELSE 0 END;
    is_skip := CASE WHEN r.y IS NULL THEN 1 ELSE 0 END;
    is_decided := CASE WHEN r.y = 0 OR r.y = 1 THEN 1 ELSE 0 END;
    is_left := CASE WHEN (r.y = 0 AND r.shown = 'a_left') OR (r.y = 1 AND r.shown = 'b_left') THEN 1 ELSE 0 END;
    IF s = 1 THEN
        INSERT INTO pair_tallies AS t (pair_id, project_id, kind, import_key, n_a, n_b, n_eq, n_skip)
        VALUES (r.pair_id, r.project_id, k, ik, is_a, is_b, is_eq, is_skip)
        ON CONFLICT (pair_id) DO UPDATE SET n_a = t.n_a + EXCLUDED.n_a, n_b = t.n_b + EXCLUDED.n_b,
            n_eq = t.n_eq + EXCLUDED.n_eq, n_skip = t.n_skip + EXCLUDED.n_skip;
        INSERT INTO annotator_tallies AS t (project_id, annotator_id, kind, import_key, labels, skips, late, decided, left_picks, first_ms, last_ms)
        VALUES (r.project_id, r.annotator_id, k, ik, 1, is_skip, r.late, is_decided, is_left, r.created_ms, r.created_ms)
        ON CONFLICT (project_id, annotator_id, kind, import_key) DO UPDATE SET labels = t.labels + 1,
            skips = t.skips + EXCLUDED.skips, late = t.late + EXCLUDED.late, decided = t.decided + EXCLUDED.decided,
            left_picks = t.left_picks + EXCLUDED.left_picks, first_ms = LEAST(t.first_ms, EXCLUDED.first_ms),
            last_ms = GREATEST(t.last_ms, EXCLUDED.last_ms);
    ELSE
        UPDATE pair_tallies SET n_a = n_a - is_a, n_b = n_b - is_b, n_eq = n_eq - is_eq, n_skip = n_skip - is_skip
        WHERE pair_id = r.pair_id;
        DELETE FROM pair_tallies WHERE pair_id = r.pair_id AND n_a + n_b + n_eq + n_skip = 0;
        UPDATE annotator_tallies SET labels = labels - 1, skips = skips - is_skip, late = late - r.late,
            decided = decided - is_decided, left_picks = left_picks - is_left
        WHERE project_id = r.project_id AND annotator_id = r.annotator_id AND kind = k AND import_key = ik;
        DELETE FROM annotator_tallies WHERE project_id = r.project_id AND annotator_id = r.annotator_id
            AND kind = k AND import_key = ik AND labels = 0;
    END IF;
    INSERT INTO hour_tallies AS t (project_id, kind, import_key, hour, labels, shard)
    VALUES (r.project_id, k, ik, r.created_ms / 3600000, s, pg_backend_pid() % 16)
    ON CONFLICT (project_id, kind, import_key, hour, shard) DO UPDATE SET labels = t.labels + EXCLUDED.labels;
    RETURN NULL;
END $$;
CREATE TRIGGER labels_tally AFTER INSERT OR DELETE ON labels FOR EACH ROW EXECUTE FUNCTION labels_tally();

-- A pair's contribution to its vote count's sums, added (sign 1) or taken away (-1), in this
-- connection's shard.
CREATE FUNCTION vote_tally_add(p BIGINT, kd TEXT, ik BIGINT, sign BIGINT, a BIGINT, b BIGINT, e BIGINT)
RETURNS void LANGUAGE plpgsql AS $$
DECLARE
    votes BIGINT := a + b + e;
BEGIN
    INSERT INTO vote_tallies AS v (project_id, kind, import_key, m, items, unanimous, sa, sb, se, saa, sbb, see, sab, sae, sbe, shard)
    VALUES (p, kd, ik, votes, sign,
            sign * (CASE WHEN votes >= 2 AND (b + e = 0 OR a + e = 0 OR a + b = 0) THEN 1 ELSE 0 END),
            sign * a, sign * b, sign * e, sign * a * a, sign * b * b, sign * e * e,
            sign * a * b, sign * a * e, sign * b * e, pg_backend_pid() % 16)
    ON CONFLICT (project_id, kind, import_key, m, shard) DO UPDATE SET items = v.items + EXCLUDED.items,
        unanimous = v.unanimous + EXCLUDED.unanimous, sa = v.sa + EXCLUDED.sa, sb = v.sb + EXCLUDED.sb,
        se = v.se + EXCLUDED.se, saa = v.saa + EXCLUDED.saa, sbb = v.sbb + EXCLUDED.sbb, see = v.see + EXCLUDED.see,
        sab = v.sab + EXCLUDED.sab, sae = v.sae + EXCLUDED.sae, sbe = v.sbe + EXCLUDED.sbe;
END $$;

-- A pair's tally moved: its old row leaves its vote count, the new one arrives. The row of
-- the smaller count is written first, so a submit (m to m + 1) and an undo (m + 1 to m) on one
-- shard lock rows in the same order and cannot deadlock.
CREATE FUNCTION pair_tallies_votes() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    IF TG_OP = 'UPDATE' AND NEW.n_a + NEW.n_b + NEW.n_eq < OLD.n_a + OLD.n_b + OLD.n_eq THEN
        PERFORM vote_tally_add(NEW.project_id, NEW.kind, NEW.import_key, 1, NEW.n_a, NEW.n_b, NEW.n_eq);
        PERFORM vote_tally_add(OLD.project_id, OLD.kind, OLD.import_key, -1, OLD.n_a, OLD.n_b, OLD.n_eq);
        RETURN NULL;
    END IF;
    IF TG_OP IN ('UPDATE', 'DELETE') THEN
        PERFORM vote_tally_add(OLD.project_id, OLD.kind, OLD.import_key, -1, OLD.n_a, OLD.n_b, OLD.n_eq);
    END IF;
    IF TG_OP IN ('UPDATE', 'INSERT') THEN
        PERFORM vote_tally_add(NEW.project_id, NEW.kind, NEW.import_key, 1, NEW.n_a, NEW.n_b, NEW.n_eq);
    END IF;
    RETURN NULL;
END $$;
CREATE TRIGGER pair_tallies_votes AFTER INSERT OR UPDATE OR DELETE ON pair_tallies
    FOR EACH ROW EXECUTE FUNCTION pair_tallies_votes();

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
    PRIMARY KEY (project_id, kind, import_key, m)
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
    PRIMARY KEY (project_id, kind, import_key, hour)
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

-- Kept from here on.
CREATE TRIGGER labels_tally_insert AFTER INSERT ON labels BEGIN
    INSERT INTO pair_tallies (pair_id, project_id, kind, import_key, n_a, n_b, n_eq, n_skip)
    SELECT NEW.pair_id, NEW.project_id, p.kind, COALESCE(p.import_id, 0),
           CASE WHEN NEW.y < 0.5 THEN 1 ELSE 0 END, CASE WHEN NEW.y > 0.5 THEN 1 ELSE 0 END,
           CASE WHEN NEW.y = 0.5 THEN 1 ELSE 0 END, CASE WHEN NEW.y IS NULL THEN 1 ELSE 0 END
    FROM pairs p WHERE p.id = NEW.pair_id
    ON CONFLICT (pair_id) DO UPDATE SET n_a = n_a + excluded.n_a, n_b = n_b + excluded.n_b,
        n_eq = n_eq + excluded.n_eq, n_skip = n_skip + excluded.n_skip;
    INSERT INTO annotator_tallies (project_id, annotator_id, kind, import_key, labels, skips, late, decided, left_picks, first_ms, last_ms)
    SELECT NEW.project_id, NEW.annotator_id, p.kind, COALESCE(p.import_id, 0), 1,
           CASE WHEN NEW.y IS NULL THEN 1 ELSE 0 END, NEW.late,
           CASE WHEN NEW.y = 0 OR NEW.y = 1 THEN 1 ELSE 0 END,
           CASE WHEN (NEW.y = 0 AND NEW.shown = 'a_left') OR (NEW.y = 1 AND NEW.shown = 'b_left') THEN 1 ELSE 0 END,
           NEW.created_ms, NEW.created_ms
    FROM pairs p WHERE p.id = NEW.pair_id
    ON CONFLICT (project_id, annotator_id, kind, import_key) DO UPDATE SET labels = labels + 1,
        skips = skips + excluded.skips, late = late + excluded.late, decided = decided + excluded.decided,
        left_picks = left_picks + excluded.left_picks, first_ms = MIN(first_ms, excluded.first_ms),
        last_ms = MAX(last_ms, excluded.last_ms);
    INSERT INTO hour_tallies (project_id, kind, import_key, hour, labels)
    SELECT NEW.project_id, p.kind, COALESCE(p.import_id, 0), NEW.created_ms / 3600000, 1
    FROM pairs p WHERE p.id = NEW.pair_id
    ON CONFLICT (project_id, kind, import_key, hour) DO UPDATE SET labels = labels + 1;
END;

CREATE TRIGGER labels_tally_delete AFTER DELETE ON labels BEGIN
    UPDATE pair_tallies SET n_a = n_a - (CASE WHEN OLD.y < 0.5 THEN 1 ELSE 0 END),
        n_b = n_b - (CASE WHEN OLD.y > 0.5 THEN 1 ELSE 0 END), n_eq = n_eq - (CASE WHEN OLD.y = 0.5 THEN 1 ELSE 0 END),
        n_skip = n_skip - (CASE WHEN OLD.y IS NULL THEN 1 ELSE 0 END)
    WHERE pair_id = OLD.pair_id;
    DELETE FROM pair_tallies WHERE pair_id = OLD.pair_id AND n_a + n_b + n_eq + n_skip = 0;
    UPDATE annotator_tallies SET labels = labels - 1, skips = skips - (CASE WHEN OLD.y IS NULL THEN 1 ELSE 0 END),
        late = late - OLD.late, decided = decided - (CASE WHEN OLD.y = 0 OR OLD.y = 1 THEN 1 ELSE 0 END),
        left_picks = left_picks - (CASE WHEN (OLD.y = 0 AND OLD.shown = 'a_left') OR (OLD.y = 1 AND OLD.shown = 'b_left') THEN 1 ELSE 0 END)
    WHERE project_id = OLD.project_id AND annotator_id = OLD.annotator_id
      AND (kind, import_key) = (SELECT p.kind, COALESCE(p.import_id, 0) FROM pairs p WHERE p.id = OLD.pair_id);
    DELETE FROM annotator_tallies WHERE project_id = OLD.project_id AND annotator_id = OLD.annotator_id AND labels = 0;
    UPDATE hour_tallies SET labels = labels - 1
    WHERE project_id = OLD.project_id AND hour = OLD.created_ms / 3600000
      AND (kind, import_key) = (SELECT p.kind, COALESCE(p.import_id, 0) FROM pairs p WHERE p.id = OLD.pair_id);
    DELETE FROM hour_tallies WHERE project_id = OLD.project_id AND hour = OLD.created_ms / 3600000 AND labels = 0;
END;

-- A pair's contribution to its vote count's sums, moved when its tally changes.
CREATE TRIGGER pair_tallies_votes_insert AFTER INSERT ON pair_tallies BEGIN
    INSERT INTO vote_tallies (project_id, kind, import_key, m, items, unanimous, sa, sb, se, saa, sbb, see, sab, sae, sbe)
    VALUES (NEW.project_id, NEW.kind, NEW.import_key, NEW.n_a + NEW.n_b + NEW.n_eq, 1,
            CASE WHEN NEW.n_a + NEW.n_b + NEW.n_eq >= 2 AND (NEW.n_b + NEW.n_eq = 0 OR NEW.n_a + NEW.n_eq = 0 OR NEW.n_a + NEW.n_b = 0) THEN 1 ELSE 0 END,
            NEW.n_a, NEW.n_b, NEW.n_eq, NEW.n_a * NEW.n_a, NEW.n_b * NEW.n_b, NEW.n_eq * NEW.n_eq,
            NEW.n_a * NEW.n_b, NEW.n_a * NEW.n_eq, NEW.n_b * NEW.n_eq)
    ON CONFLICT (project_id, kind, import_key, m) DO UPDATE SET items = items + 1, unanimous = unanimous + excluded.unanimous,
        sa = sa + excluded.sa, sb = sb + excluded.sb, se = se + excluded.se, saa = saa + excluded.saa,
        sbb = sbb + excluded.sbb, see = see + excluded.see, sab = sab + excluded.sab, sae = sae + excluded.sae,
        sbe = sbe + excluded.sbe;
END;

CREATE TRIGGER pair_tallies_votes_delete AFTER DELETE ON pair_tallies BEGIN
    UPDATE vote_tallies SET items = items - 1,
        unanimous = unanimous - (CASE WHEN OLD.n_a + OLD.n_b + OLD.n_eq >= 2 AND (OLD.n_b + OLD.n_eq = 0 OR OLD.n_a + OLD.n_eq = 0 OR OLD.n_a + OLD.n_b = 0) THEN 1 ELSE 0 END),
        sa = sa - OLD.n_a, sb = sb - OLD.n_b, se = se - OLD.n_eq, saa = saa - OLD.n_a * OLD.n_a,
        sbb = sbb - OLD.n_b * OLD.n_b, see = see - OLD.n_eq * OLD.n_eq, sab = sab - OLD.n_a * OLD.n_b,
        sae = sae - OLD.n_a * OLD.n_eq, sbe = sbe - OLD.n_b * OLD.n_eq
    WHERE project_id = OLD.project_id AND kind = OLD.kind AND import_key = OLD.import_key AND m = OLD.n_a + OLD.n_b + OLD.n_eq;
END;

-- An update is the old row leaving and the new one arriving.
CREATE TRIGGER pair_tallies_votes_update AFTER UPDATE ON pair_tallies BEGIN
    UPDATE vote_tallies SET items = items - 1,
        unanimous = unanimous - (CASE WHEN OLD.n_a + OLD.n_b + OLD.n_eq >= 2 AND (OLD.n_b + OLD.n_eq = 0 OR OLD.n_a + OLD.n_eq = 0 OR OLD.n_a + OLD.n_b = 0) THEN 1 ELSE 0 END),
        sa = sa - OLD.n_a, sb = sb - OLD.n_b, se = se - OLD.n_eq, saa = saa - OLD.n_a * OLD.n_a,
        sbb = sbb - OLD.n_b * OLD.n_b, see = see - OLD.n_eq * OLD.n_eq, sab = sab - OLD.n_a * OLD.n_b,
        sae = sae - OLD.n_a * OLD.n_eq, sbe = sbe - OLD.n_b * OLD.n_eq
    WHERE project_id = OLD.project_id AND kind = OLD.kind AND import_key = OLD.import_key AND m = OLD.n_a + OLD.n_b + OLD.n_eq;
    INSERT INTO vote_tallies (project_id, kind, import_key, m, items, unanimous, sa, sb, se, saa, sbb, see, sab, sae, sbe)
    VALUES (NEW.project_id, NEW.kind, NEW.import_key, NEW.n_a + NEW.n_b + NEW.n_eq, 1,
            CASE WHEN NEW.n_a + NEW.n_b + NEW.n_eq >= 2 AND (NEW.n_b + NEW.n_eq = 0 OR NEW.n_a + NEW.n_eq = 0 OR NEW.n_a + NEW.n_b = 0) THEN 1 ELSE 0 END,
            NEW.n_a, NEW.n_b, NEW.n_eq, NEW.n_a * NEW.n_a, NEW.n_b * NEW.n_b, NEW.n_eq * NEW.n_eq,
            NEW.n_a * NEW.n_b, NEW.n_a * NEW.n_eq, NEW.n_b * NEW.n_eq)
    ON CONFLICT (project_id, kind, import_key, m) DO UPDATE SET items = items + 1, unanimous = unanimous + excluded.unanimous,
        sa = sa + excluded.sa, sb = sb + excluded.sb, se = se + excluded.se, saa = saa + excluded.saa,
        sbb = sbb + excluded.sbb, see = see + excluded.see, sab = sab + excluded.sab, sae = sae + excluded.sae,
        sbe = sbe + excluded.sbe;
END;

-- Issue 13: a label import may write its labels as another annotator than the researcher who
-- imported them: a Uni-RLHF crowd file's labels are the "uni-rlhf" annotator's, so that the
-- project's own crowd, its aggregation and its stats tell them apart. NULL: the importer's.
ALTER TABLE label_imports ADD COLUMN label_as BIGINT REFERENCES users (id);

-- A project's settings carry a version that every save raises: a form made from an older
-- version is refused instead of reverting another tab's change (issue 37).
ALTER TABLE projects ADD COLUMN settings_version BIGINT NOT NULL DEFAULT 1;

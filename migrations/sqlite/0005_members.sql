-- Issue 14: projects have members. A researcher sees and changes only the projects they are a
-- member of (admins: every project): viewers read, editors also change (settings, invites,
-- labels, training), owners also manage the members. A project's creator is its first owner;
-- projects made before this, by a researcher, keep their creator as owner. Projects made by
-- the server itself (the demo) or the CLI have no owner until an admin adds one.
CREATE TABLE project_members (
    project_id BIGINT NOT NULL REFERENCES projects (id),
    user_id BIGINT NOT NULL REFERENCES users (id),
    role TEXT NOT NULL CHECK (role IN ('owner', 'editor', 'viewer')),
    added_ms BIGINT NOT NULL,
    PRIMARY KEY (project_id, user_id)
);
CREATE INDEX project_members_user ON project_members (user_id);
INSERT INTO project_members (project_id, user_id, role, added_ms)
    SELECT p.id, p.created_by, 'owner', p.created_ms FROM projects p JOIN users u ON u.id = p.created_by
    WHERE u.role IN ('researcher', 'admin');

//! Project membership: who of the researchers may read, change or manage a project, and which
//! project a resource (run, evaluation, reward version, ...) belongs to, for the route guard.

use super::{Result, Store, StoreError, now_ms};
use serde::Serialize;
use sqlx::FromRow;

/// A researcher's role in one project. Ordered: a higher one may do everything a lower may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MemberRole {
    /// Reads the project: pages, labels, runs, exports, downloads.
    Viewer,
    /// Also changes it: settings, invites, gold answers, label imports, training, evaluations.
    Editor,
    /// Also manages its members.
    Owner,
}

impl MemberRole {
    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            MemberRole::Viewer => "viewer",
            MemberRole::Editor => "editor",
            MemberRole::Owner => "owner",
        }
    }

    /// Parses a stored or submitted name.
    pub fn parse(s: &str) -> Option<MemberRole> {
        match s {
            "viewer" => Some(MemberRole::Viewer),
            "editor" => Some(MemberRole::Editor),
            "owner" => Some(MemberRole::Owner),
            _ => None,
        }
    }
}

impl TryFrom<String> for MemberRole {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<MemberRole, String> {
        MemberRole::parse(&s).ok_or_else(|| format!("stored member role {s:?}"))
    }
}

/// One member of a project.
#[derive(Debug, Clone, Serialize, FromRow)]
pub struct MemberRow {
    /// The user.
    pub user_id: i64,
    /// Their name.
    pub name: String,
    /// Their role in the project.
    #[sqlx(try_from = "String")]
    pub role: MemberRole,
    /// Added, epoch ms.
    pub added_ms: i64,
}

/// The resources a route may name by id, with the table that says their project. A route's
/// path names the kind (`/api/v1/runs/{id}` is a run): see `server::auth::scope_of`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Owned {
    /// `/projects/{id}`.
    Project,
    /// `/runs/{id}`.
    Run,
    /// `/evaluations/{id}`.
    Evaluation,
    /// `/reward-versions/{id}`.
    RewardVersion,
    /// `/relabels/{id}`.
    Relabel,
    /// `/jobs/{id}` (a job of no project belongs to the admins).
    Job,
    /// `/invites/{id}`.
    Invite,
    /// `/pairs/{id}`.
    Pair,
}

impl Owned {
    fn table(self) -> &'static str {
        match self {
            Owned::Project => "projects",
            Owned::Run => "runs",
            Owned::Evaluation => "evaluations",
            Owned::RewardVersion => "reward_versions",
            Owned::Relabel => "relabels",
            Owned::Job => "jobs",
            Owned::Invite => "invites",
            Owned::Pair => "pairs",
        }
    }

    /// What it is called in a message.
    pub fn noun(self) -> &'static str {
        match self {
            Owned::Project => "project",
            Owned::Run => "run",
            Owned::Evaluation => "evaluation",
            Owned::RewardVersion => "reward version",
            Owned::Relabel => "relabel",
            Owned::Job => "job",
            Owned::Invite => "invite",
            Owned::Pair => "pair",
        }
    }
}

impl Store {
    /// The project `id` of kind `what` belongs to: `Ok(None)` for a job of no project, not
    /// found when there is no such row.
    pub async fn project_of(&self, what: Owned, id: i64) -> Result<Option<i64>> {
        let column = if what == Owned::Project { "id" } else { "project_id" };
        let sql = format!("SELECT {column} AS p FROM {} WHERE id = $1", what.table());
        let project: Option<Option<i64>> =
            sqlx::query_scalar(sqlx::AssertSqlSafe(sql)).bind(id).fetch_optional(self.reader()).await?;
        project.ok_or_else(|| StoreError::NotFound(format!("{} {id}", what.noun())))
    }

    /// `user_id`'s role in a project, if a member.
    pub async fn member_role(&self, project_id: i64, user_id: i64) -> Result<Option<MemberRole>> {
        let role: Option<String> =
            sqlx::query_scalar("SELECT role FROM project_members WHERE project_id = $1 AND user_id = $2")
                .bind(project_id)
                .bind(user_id)
                .fetch_optional(self.reader())
                .await?;
        role.map(|s| MemberRole::try_from(s).map_err(StoreError::Invalid)).transpose()
    }

    /// The ids of the projects `user_id` is a member of.
    pub async fn member_projects(&self, user_id: i64) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar("SELECT project_id FROM project_members WHERE user_id = $1")
            .bind(user_id)
            .fetch_all(self.reader())
            .await?)
    }

    /// A project's members, owners first.
    pub async fn members(&self, project_id: i64) -> Result<Vec<MemberRow>> {
        Ok(sqlx::query_as(
            "SELECT m.user_id, u.name, m.role, m.added_ms FROM project_members m JOIN users u ON u.id = m.user_id \
             WHERE m.project_id = $1 ORDER BY m.role = 'owner' DESC, u.name",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// Adds a member or changes their role (`None` removes them). A project keeps at least one
    /// owner once it has had one: the change that would leave none is refused.
    pub async fn set_member(&self, project_id: i64, user_id: i64, role: Option<MemberRole>) -> Result<()> {
        let mut tx = self.begin_write().await?;
        let was: Option<String> =
            sqlx::query_scalar("SELECT role FROM project_members WHERE project_id = $1 AND user_id = $2")
                .bind(project_id)
                .bind(user_id)
                .fetch_optional(&mut *tx)
                .await?;
        if was.as_deref() == Some("owner") && role != Some(MemberRole::Owner) {
            let owners: i64 = sqlx::query_scalar(
                "SELECT COUNT(*) FROM project_members WHERE project_id = $1 AND role = 'owner'",
            )
            .bind(project_id)
            .fetch_one(&mut *tx)
            .await?;
            if owners <= 1 {
                return Err(StoreError::Conflict(
                    "this is the project's only owner: make another member owner first".into(),
                ));
            }
        }
        sqlx::query("DELETE FROM project_members WHERE project_id = $1 AND user_id = $2")
            .bind(project_id)
            .bind(user_id)
            .execute(&mut *tx)
            .await?;
        // A member who may no longer label (removed, or now a viewer) gives back the pairs
        // they hold, so that others get them now rather than when the leases run out.
        if role.is_none_or(|r| r < MemberRole::Editor) {
            sqlx::query(
                "DELETE FROM leases WHERE project_id = $1 AND annotator_id = $2 AND state = 'leased'",
            )
            .bind(project_id)
            .bind(user_id)
            .execute(&mut *tx)
            .await?;
        }
        if let Some(role) = role {
            sqlx::query(
                "INSERT INTO project_members (project_id, user_id, role, added_ms) VALUES ($1, $2, $3, $4)",
            )
            .bind(project_id)
            .bind(user_id)
            .bind(role.as_str())
            .bind(now_ms())
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }
}

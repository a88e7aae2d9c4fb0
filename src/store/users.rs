//! Accounts: users and their roles, sessions, one-time sign-in links, API tokens, invites.
//! Secrets are never stored: sessions, links, tokens and invites are kept as SHA-256 hashes
//! of the random value the user holds.

use super::{DbKind, Result, Store, StoreError, is_unique_violation, now_ms};
use sqlx::FromRow;

/// What a user may do. Ordered: a higher role may do everything a lower one may.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Labels the pairs of the one project they were invited to.
    Annotator,
    /// Creates projects, invites annotators, reads and exports labels.
    Researcher,
    /// Everything, including accounts.
    Admin,
}

impl Role {
    /// The name stored in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Annotator => "annotator",
            Role::Researcher => "researcher",
            Role::Admin => "admin",
        }
    }

    /// Parses a stored or submitted role name.
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "annotator" => Some(Role::Annotator),
            "researcher" => Some(Role::Researcher),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

impl TryFrom<String> for Role {
    type Error = String;

    fn try_from(s: String) -> std::result::Result<Role, String> {
        Role::parse(&s).ok_or_else(|| format!("stored role {s:?}"))
    }
}

/// A user.
#[derive(Debug, Clone, serde::Serialize, FromRow)]
pub struct UserRow {
    /// Id.
    pub id: i64,
    /// Unique name (annotators from invites get a generated one).
    pub name: String,
    /// Role.
    #[sqlx(try_from = "String")]
    pub role: Role,
    /// The project an annotator belongs to.
    pub project_id: Option<i64>,
    /// The crowd platform's worker id, if the invite link carried one.
    pub external_id: Option<String>,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Argon2 PHC string, if the user has a password.
    #[serde(skip)]
    pub password_hash: Option<String>,
}

/// Who an annotator is, as a researcher reads it: the generated name, the crowd platform's
/// worker id (PROLIFIC_PID or worker_id) and the invite link they came through.
#[derive(Debug, Clone, serde::Serialize, sqlx::FromRow)]
pub struct Person {
    /// User id.
    pub id: i64,
    /// Unique name (generated for invitees).
    pub name: String,
    /// The crowd platform's worker id, if the invite link carried one.
    pub external_id: Option<String>,
    /// The invite's name, for those who joined through one.
    pub invite: Option<String>,
}

impl Person {
    /// One line: the worker id and the invite where there are, else the name.
    pub fn shown(&self) -> String {
        match (&self.external_id, &self.invite) {
            (Some(x), Some(i)) => format!("{x} ({i})"),
            (Some(x), None) => x.clone(),
            (None, Some(i)) => format!("{i} #{}", self.id),
            (None, None) => self.name.clone(),
        }
    }
}

const USER_COLS: &str = "id, name, role, project_id, external_id, created_ms, password_hash";

/// A live session.
#[derive(Debug, Clone, FromRow)]
pub struct SessionRow {
    /// The signed-in user.
    #[sqlx(flatten)]
    pub user: UserRow,
    /// The session's CSRF token, echoed by every form and page-made API call.
    pub csrf: String,
    /// Expiry, epoch ms.
    pub expires_ms: i64,
}

/// An invite link's row.
#[derive(Debug, Clone, serde::Serialize, FromRow)]
pub struct InviteRow {
    /// Id.
    pub id: i64,
    /// Project.
    pub project_id: i64,
    /// The researcher's name for it (e.g. "Prolific batch 1").
    pub name: String,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Revoked, epoch ms.
    pub revoked_ms: Option<i64>,
    /// Annotators who joined through it.
    pub joined: i64,
    /// The most accounts it makes.
    pub max_accounts: i64,
}

/// An API token's row (never the token).
#[derive(Debug, Clone, serde::Serialize, FromRow)]
pub struct ApiTokenRow {
    /// Id.
    pub id: i64,
    /// Owner.
    pub user_id: i64,
    /// Name given at creation.
    pub name: String,
    /// Created, epoch ms.
    pub created_ms: i64,
    /// Revoked, epoch ms.
    pub revoked_ms: Option<i64>,
}

impl Store {
    /// Creates a user; a taken name is a conflict.
    pub async fn create_user(&self, name: &str, role: Role, password_hash: Option<&str>) -> Result<UserRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "INSERT INTO users (name, role, password_hash, created_ms) VALUES ($1, $2, $3, $4) RETURNING {USER_COLS}"
        )))
        .bind(name)
        .bind(role.as_str())
        .bind(password_hash)
        .bind(now_ms())
        .fetch_all(self.write_pool())
        .await
        .and_then(super::one)
        .map_err(|e| match is_unique_violation(&e) {
            true => StoreError::Conflict(format!("a user named {name:?} exists")),
            false => e.into(),
        })
    }

    /// The annotator account named `name` that labels from outside arrive as (`uni-rlhf`):
    /// made on first use, with no password, so nobody signs in as it. A person's account of
    /// that name is a conflict.
    pub async fn import_annotator(&self, name: &str) -> Result<UserRow> {
        if let Some(u) = self.user_by_name(name).await? {
            return match (u.role, u.password_hash.is_none()) {
                (Role::Annotator, true) => Ok(u),
                _ => Err(StoreError::Conflict(format!(
                    "the account {name:?} belongs to a person: rename it to import labels as {name:?}"
                ))),
            };
        }
        match self.create_user(name, Role::Annotator, None).await {
            // Another import made it meanwhile.
            Err(StoreError::Conflict(_)) => {
                self.user_by_name(name).await?.ok_or_else(|| StoreError::NotFound(format!("user {name:?}")))
            }
            other => other,
        }
    }

    /// Everyone who labeled in `project_id` or belongs to it, with their invite's name (who
    /// labeled is read off the tallies: a few rows per person, not one per label).
    pub async fn people(&self, project_id: i64) -> Result<Vec<Person>> {
        Ok(sqlx::query_as::<_, Person>(
            "SELECT u.id, u.name, u.external_id, i.name AS invite FROM users u \
             LEFT JOIN invites i ON i.id = u.invite_id \
             WHERE u.project_id = $1 OR u.id IN (SELECT t.annotator_id FROM annotator_tallies t WHERE t.project_id = $1) \
             ORDER BY u.id",
        )
        .bind(project_id)
        .fetch_all(self.reader())
        .await?)
    }

    /// A user by id.
    pub async fn user(&self, id: i64) -> Result<UserRow> {
        sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {USER_COLS} FROM users WHERE id = $1")))
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("user {id}")))
    }

    /// A user by name.
    pub async fn user_by_name(&self, name: &str) -> Result<Option<UserRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!("SELECT {USER_COLS} FROM users WHERE name = $1")))
            .bind(name)
            .fetch_optional(self.reader())
            .await?)
    }

    /// All users with a role of at least researcher.
    pub async fn staff(&self) -> Result<Vec<UserRow>> {
        Ok(sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT {USER_COLS} FROM users WHERE role <> 'annotator' ORDER BY id"
        )))
        .fetch_all(self.reader())
        .await?)
    }

    /// Stores a session.
    pub async fn create_session(
        &self,
        token_hash: &str,
        user_id: i64,
        csrf: &str,
        ttl_ms: i64,
    ) -> Result<()> {
        let now = now_ms();
        sqlx::query(
            "INSERT INTO sessions (token_hash, user_id, csrf, created_ms, expires_ms) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(token_hash)
        .bind(user_id)
        .bind(csrf)
        .bind(now)
        .bind(now + ttl_ms)
        .execute(self.write_pool())
        .await?;
        Ok(())
    }

    /// The unexpired session with this token hash (one query: it runs on every request).
    pub async fn session(&self, token_hash: &str) -> Result<Option<SessionRow>> {
        Ok(sqlx::query_as(
            "SELECT u.id, u.name, u.role, u.project_id, u.external_id, u.created_ms, u.password_hash, s.csrf, \
             s.expires_ms FROM sessions s JOIN users u ON u.id = s.user_id WHERE s.token_hash = $1 AND s.expires_ms > $2",
        )
        .bind(token_hash)
        .bind(now_ms())
        .fetch_optional(self.reader())
        .await?)
    }

    /// Ends a session.
    pub async fn delete_session(&self, token_hash: &str) -> Result<()> {
        sqlx::query("DELETE FROM sessions WHERE token_hash = $1")
            .bind(token_hash)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// Stores a one-time sign-in link for `user_id`.
    pub async fn create_signin_link(&self, token_hash: &str, user_id: i64, ttl_ms: i64) -> Result<()> {
        sqlx::query("INSERT INTO signin_links (token_hash, user_id, expires_ms) VALUES ($1, $2, $3)")
            .bind(token_hash)
            .bind(user_id)
            .bind(now_ms() + ttl_ms)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// Uses up a sign-in link: its user, once; `None` if unknown, used or expired.
    pub async fn consume_signin_link(&self, token_hash: &str) -> Result<Option<UserRow>> {
        let now = now_ms();
        let user: Option<i64> = sqlx::query_scalar(
            "UPDATE signin_links SET used_ms = $1 WHERE token_hash = $2 AND used_ms IS NULL AND expires_ms > $1 RETURNING user_id",
        )
        .bind(now)
        .bind(token_hash)
        // Read to the end: the autocommit's failure surfaces ([`super::one`]).
        .fetch_all(self.write_pool())
        .await?
        .into_iter()
        .next();
        match user {
            Some(id) => Ok(Some(self.user(id).await?)),
            None => Ok(None),
        }
    }

    /// Stores an API token.
    pub async fn create_api_token(&self, user_id: i64, name: &str, token_hash: &str) -> Result<ApiTokenRow> {
        Ok(sqlx::query_as(
            "INSERT INTO api_tokens (user_id, name, token_hash, created_ms) VALUES ($1, $2, $3, $4) \
             RETURNING id, user_id, name, created_ms, revoked_ms",
        )
        .bind(user_id)
        .bind(name)
        .bind(token_hash)
        .bind(now_ms())
        .fetch_all(self.write_pool())
        .await
        .and_then(super::one)?)
    }

    /// The owner of an unrevoked API token.
    pub async fn api_token_user(&self, token_hash: &str) -> Result<Option<UserRow>> {
        let user: Option<i64> =
            sqlx::query_scalar("SELECT user_id FROM api_tokens WHERE token_hash = $1 AND revoked_ms IS NULL")
                .bind(token_hash)
                .fetch_optional(self.reader())
                .await?;
        match user {
            Some(id) => Ok(Some(self.user(id).await?)),
            None => Ok(None),
        }
    }

    /// Revokes one of `user_id`'s tokens.
    pub async fn revoke_api_token(&self, user_id: i64, id: i64) -> Result<()> {
        let done = sqlx::query(
            "UPDATE api_tokens SET revoked_ms = $1 WHERE id = $2 AND user_id = $3 AND revoked_ms IS NULL",
        )
        .bind(now_ms())
        .bind(id)
        .bind(user_id)
        .execute(self.write_pool())
        .await?;
        match done.rows_affected() {
            0 => Err(StoreError::NotFound(format!("active API token {id}"))),
            _ => Ok(()),
        }
    }

    /// Stores an invite link for a project.
    pub async fn create_invite(
        &self,
        project_id: i64,
        name: &str,
        token_hash: &str,
        max_accounts: i64,
    ) -> Result<InviteRow> {
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO invites (project_id, name, token_hash, created_ms, max_accounts) \
             VALUES ($1, $2, $3, $4, $5) RETURNING id",
        )
        .bind(project_id)
        .bind(name)
        .bind(token_hash)
        .bind(now_ms())
        .bind(max_accounts)
        .fetch_all(self.write_pool())
        .await
        .and_then(super::one)?;
        self.invite(id).await
    }

    /// One invite.
    pub async fn invite(&self, id: i64) -> Result<InviteRow> {
        sqlx::query_as(INVITE_SELECT_ONE)
            .bind(id)
            .fetch_optional(self.reader())
            .await?
            .ok_or_else(|| StoreError::NotFound(format!("invite {id}")))
    }

    /// A project's invites.
    pub async fn invites(&self, project_id: i64) -> Result<Vec<InviteRow>> {
        Ok(sqlx::query_as(INVITE_SELECT_PROJECT).bind(project_id).fetch_all(self.reader()).await?)
    }

    /// Revokes an invite: its link stops working; annotators who joined keep their sessions'
    /// work but cannot sign in through it again.
    pub async fn revoke_invite(&self, id: i64) -> Result<()> {
        let done = sqlx::query("UPDATE invites SET revoked_ms = $1 WHERE id = $2 AND revoked_ms IS NULL")
            .bind(now_ms())
            .bind(id)
            .execute(self.write_pool())
            .await?;
        if done.rows_affected() == 0 {
            return Err(StoreError::NotFound(format!("active invite {id}")));
        }
        // Sessions of its annotators end too, so a leaked link is shut at once.
        sqlx::query("DELETE FROM sessions WHERE user_id IN (SELECT id FROM users WHERE invite_id = $1)")
            .bind(id)
            .execute(self.write_pool())
            .await?;
        Ok(())
    }

    /// The annotator for someone opening an unrevoked invite: the one already made for this
    /// `external_id` (a returning Prolific worker), else a new one. `None` if the invite is
    /// unknown or revoked.
    pub async fn join_invite(&self, token_hash: &str, external_id: Option<&str>) -> Result<Option<UserRow>> {
        let invite: Option<(i64, i64)> =
            sqlx::query_as("SELECT id, project_id FROM invites WHERE token_hash = $1 AND revoked_ms IS NULL")
                .bind(token_hash)
                .fetch_optional(self.reader())
                .await?;
        let Some((invite_id, project_id)) = invite else { return Ok(None) };
        if let Some(ext) = external_id {
            let found: Option<i64> =
                sqlx::query_scalar("SELECT id FROM users WHERE invite_id = $1 AND external_id = $2")
                    .bind(invite_id)
                    .bind(ext)
                    .fetch_optional(self.reader())
                    .await?;
            if let Some(id) = found {
                return Ok(Some(self.user(id).await?));
            }
        }
        // A name nobody picks by hand: invite id plus a counter-free random tail.
        for _ in 0..4 {
            let name = format!("i{invite_id}-{:08x}", rand::random::<u32>());
            let mut tx = self.begin_write().await?;
            // The count and the insert in one write transaction (Postgres locks the invite's
            // row), so that racing joins cannot pass the limit together.
            let lock = if self.kind == DbKind::Postgres { "FOR UPDATE" } else { "" };
            let max: i64 = sqlx::query_scalar(sqlx::AssertSqlSafe(format!(
                "SELECT max_accounts FROM invites WHERE id = $1 {lock}"
            )))
            .bind(invite_id)
            .fetch_one(&mut *tx)
            .await?;
            let joined: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users WHERE invite_id = $1")
                .bind(invite_id)
                .fetch_one(&mut *tx)
                .await?;
            if joined >= max {
                return Err(StoreError::Conflict(format!(
                    "this invite link has made its {max} accounts, the most it may: ask the researcher \
                     for a new link"
                )));
            }
            let res: sqlx::Result<UserRow> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
                "INSERT INTO users (name, role, project_id, invite_id, external_id, created_ms) \
                 VALUES ($1, 'annotator', $2, $3, $4, $5) RETURNING {USER_COLS}"
            )))
            .bind(&name)
            .bind(project_id)
            .bind(invite_id)
            .bind(external_id)
            .bind(now_ms())
            .fetch_one(&mut *tx)
            .await;
            match res {
                Ok(u) => {
                    tx.commit().await?;
                    return Ok(Some(u));
                }
                // Two tabs joining with the same worker id at once: the other one won.
                Err(e) if is_unique_violation(&e) && external_id.is_some() => {
                    drop(tx);
                    let id: i64 =
                        sqlx::query_scalar("SELECT id FROM users WHERE invite_id = $1 AND external_id = $2")
                            .bind(invite_id)
                            .bind(external_id)
                            .fetch_one(self.reader())
                            .await?;
                    return Ok(Some(self.user(id).await?));
                }
                Err(e) if is_unique_violation(&e) => continue,
                Err(e) => return Err(e.into()),
            }
        }
        Err(StoreError::Conflict("could not pick a free annotator name".into()))
    }
}

const INVITE_SELECT_ONE: &str = "SELECT i.id, i.project_id, i.name, i.created_ms, i.revoked_ms, i.max_accounts, \
     (SELECT COUNT(*) FROM users u WHERE u.invite_id = i.id) AS joined FROM invites i WHERE i.id = $1";
const INVITE_SELECT_PROJECT: &str = "SELECT i.id, i.project_id, i.name, i.created_ms, i.revoked_ms, i.max_accounts, \
     (SELECT COUNT(*) FROM users u WHERE u.invite_id = i.id) AS joined FROM invites i WHERE i.project_id = $1 ORDER BY i.id";

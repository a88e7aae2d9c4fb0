//! Ways in: staff accounts, API tokens, sessions, one-time sign-in links and invite links. Every
//! secret arrives here as sent and is stored only as its hash.

use super::{App, AppError, AppResult, random_token, token_hash};
use crate::store::{ApiTokenRow, InviteRow, Role, UserRow};

/// The accounts an invite link makes unless its creator says otherwise.
pub const DEFAULT_INVITE_ACCOUNTS: i64 = 500;
/// The most accounts one invite link may make.
pub const MAX_INVITE_ACCOUNTS: i64 = 100_000;

impl App {
    /// Whether the database answers (`/healthz`).
    pub async fn ping(&self) -> AppResult<()> {
        Ok(self.store.ping().await?)
    }

    /// A staff account (the caller checked role and password rules; a taken name is a
    /// conflict).
    pub async fn create_user(&self, name: &str, role: Role, password_hash: &str) -> AppResult<UserRow> {
        Ok(self.store.create_user(name, role, Some(password_hash)).await?)
    }

    /// A new API token for `user_id`: the secret (shown once) and its row.
    pub async fn create_api_token(&self, user_id: i64, name: &str) -> AppResult<(String, ApiTokenRow)> {
        let token = format!("pfl_{}", random_token());
        let row = self.store.create_api_token(user_id, name, &token_hash(&token)).await?;
        Ok((token, row))
    }

    /// Revokes one of `user_id`'s tokens.
    pub async fn revoke_api_token(&self, user_id: i64, id: i64) -> AppResult<()> {
        Ok(self.store.revoke_api_token(user_id, id).await?)
    }

    /// Ends the session a cookie (as sent) names.
    pub async fn end_session(&self, cookie: &str) -> AppResult<()> {
        Ok(self.store.delete_session(&token_hash(cookie)).await?)
    }

    /// A one-time sign-in link for `user_id`, valid `ttl_ms`: its secret (only the hash is
    /// stored).
    pub async fn create_signin_link(&self, user_id: i64, ttl_ms: i64) -> AppResult<String> {
        let token = random_token();
        self.store.create_signin_link(&token_hash(&token), user_id, ttl_ms).await?;
        Ok(token)
    }

    /// The user of a one-time sign-in link, using it up; `None` if unknown, used or expired.
    pub async fn use_signin_link(&self, token: &str) -> AppResult<Option<UserRow>> {
        Ok(self.store.consume_signin_link(&token_hash(token)).await?)
    }

    /// A new invite link for a project: the secret for its path (shown once) and its row. It
    /// makes at most `max_accounts` annotator accounts (default [`DEFAULT_INVITE_ACCOUNTS`],
    /// at most [`MAX_INVITE_ACCOUNTS`]).
    pub async fn create_invite(
        &self,
        project_id: i64,
        name: &str,
        max_accounts: Option<i64>,
    ) -> AppResult<(String, InviteRow)> {
        let max = max_accounts.unwrap_or(DEFAULT_INVITE_ACCOUNTS);
        if !(1..=MAX_INVITE_ACCOUNTS).contains(&max) {
            return Err(AppError::Invalid(format!(
                "max_accounts = {max}: an invite link makes 1 to {MAX_INVITE_ACCOUNTS} accounts"
            )));
        }
        self.store.project(project_id).await?;
        let token = random_token();
        let invite = self.store.create_invite(project_id, name, &token_hash(&token), max).await?;
        Ok((token, invite))
    }

    /// A project's invites.
    pub async fn invites(&self, project_id: i64) -> AppResult<Vec<InviteRow>> {
        Ok(self.store.invites(project_id).await?)
    }

    /// One invite.
    pub async fn invite(&self, id: i64) -> AppResult<InviteRow> {
        Ok(self.store.invite(id).await?)
    }

    /// Revokes an active invite (its annotators' sessions end); returns it as it now stands.
    pub async fn revoke_invite(&self, id: i64) -> AppResult<InviteRow> {
        self.store.revoke_invite(id).await?;
        Ok(self.store.invite(id).await?)
    }

    /// The annotator an invite link (as sent) makes or finds for `external_id` (a crowd
    /// platform's worker id); `None` if the link is unknown or revoked.
    pub async fn join_invite(&self, token: &str, external_id: Option<&str>) -> AppResult<Option<UserRow>> {
        Ok(self.store.join_invite(&token_hash(token), external_id).await?)
    }
}

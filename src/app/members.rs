//! Who may use a project. Admins use every project; a researcher uses the projects they are a
//! member of, as far as their role there allows (viewer < editor < owner); an annotator works
//! only on the project they were invited to. The route guard asks [`App::check_access`] with
//! what the route's path names, so the rule lives in one place and the route table says which
//! routes it covers.

use super::{App, AppError, AppResult, Role, UserRow};
use crate::store::ProjectRow;
pub use crate::store::{MemberRole, MemberRow, Owned};

/// What a route needs of the project its path names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Need {
    /// Members with at least this role (and admins).
    Member(MemberRole),
    /// Annotators of the project (their handlers confine them to their own work), and members
    /// with at least this role.
    Work(MemberRole),
}

impl App {
    /// Checks that `user` may use the `what` with `id` as `need` says; returns its project.
    /// A missing row is not found; a job of no project is the admins'.
    pub async fn check_access(&self, user: &UserRow, what: Owned, id: i64, need: Need) -> AppResult<i64> {
        let project = self.store.project_of(what, id).await?;
        let Some(project) = project else {
            return if user.role == Role::Admin {
                Ok(0)
            } else {
                Err(AppError::Forbidden(format!(
                    "{} {id} belongs to no project: only admins may use it",
                    what.noun()
                )))
            };
        };
        let least = match need {
            Need::Member(r) => r,
            Need::Work(r) => {
                if user.role == Role::Annotator {
                    return if user.project_id == Some(project) {
                        Ok(project)
                    } else {
                        Err(AppError::NotFound(format!("{} {id} not found", what.noun())))
                    };
                }
                r
            }
        };
        if user.role == Role::Admin {
            return Ok(project);
        }
        match self.store.member_role(project, user.id).await? {
            Some(r) if r >= least => Ok(project),
            Some(r) => Err(AppError::Forbidden(format!(
                "this needs the {} role in project {project}; you are a {} there",
                least.as_str(),
                r.as_str()
            ))),
            None => Err(AppError::Forbidden(format!(
                "you are not a member of project {project}: its owner or an admin can add you"
            ))),
        }
    }

    /// The projects `user` may see, newest first: all for admins, their own for researchers.
    pub async fn visible_projects(&self, user: &UserRow) -> AppResult<Vec<ProjectRow>> {
        let all = self.store.projects().await?;
        if user.role == Role::Admin {
            return Ok(all);
        }
        let mine = self.store.member_projects(user.id).await?;
        Ok(all.into_iter().filter(|p| mine.contains(&p.id)).collect())
    }

    /// A project's members.
    pub async fn members(&self, project_id: i64) -> AppResult<Vec<MemberRow>> {
        self.store.project(project_id).await?;
        Ok(self.store.members(project_id).await?)
    }

    /// Gives the researcher or admin called `name` a role in a project (`None` removes them).
    pub async fn set_member(&self, project_id: i64, name: &str, role: Option<MemberRole>) -> AppResult<()> {
        self.store.project(project_id).await?;
        let user = self
            .store
            .user_by_name(name)
            .await?
            .ok_or_else(|| AppError::Invalid(format!("there is no user called {name:?}")))?;
        if user.role == Role::Annotator {
            return Err(AppError::Invalid(format!(
                "{name} is an annotator: only researchers and admins can be members of a project"
            )));
        }
        Ok(self.store.set_member(project_id, user.id, role).await?)
    }
}

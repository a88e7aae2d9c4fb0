//! An annotator's work: the next pair (leased, drawn, order randomized per annotator and
//! pair), a label submitted (turned into y from the shown order, practice answered with
//! feedback), a label taken back.

use super::frames::{SegmentView, segment_view};
use super::members::Need;
use super::{App, AppError, AppResult};
use crate::nn::dropout::splitmix64;
use crate::store::{
    Choice, LabelRow, LeaseRow, MemberRole, Owned, PairKind, ProjectRow, Shown, Submit, UserRow,
};
use serde::{Deserialize, Serialize};

/// A pair as the annotator sees it: left and right, never which is a or b.
#[derive(Debug, Clone, Serialize)]
pub struct ShownPair {
    /// The pair.
    pub pair_id: i64,
    /// The lease.
    pub lease_id: i64,
    /// A practice pair (feedback follows the answer).
    pub practice: bool,
    /// Until when it is reserved, epoch ms.
    pub expires_ms: i64,
    /// The left segment.
    pub left: SegmentView,
    /// The right segment.
    pub right: SegmentView,
}

/// What the page shows next.
#[derive(Debug, Clone, Serialize)]
pub struct Next {
    /// The pair, or `None` when there is no more work for this annotator.
    pub pair: Option<ShownPair>,
    /// Progress of this annotator.
    pub progress: Progress,
}

/// An annotator's progress.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    /// Answers given (labels and skips), practice excluded.
    pub done: usize,
    /// Of `done`, the skips.
    pub skipped: usize,
    /// Practice pairs answered.
    pub practice_done: usize,
    /// Practice pairs wanted.
    pub practice_total: i64,
    /// The project's completion code, once there is no more work.
    pub completion_code: Option<String>,
}

/// A submit as the page (or a script) sends it.
#[derive(Debug, Clone, Deserialize)]
pub struct SubmitRequest {
    /// The pair shown.
    pub pair_id: i64,
    /// `left`, `right`, `equal` or `skip`.
    pub choice: Choice,
    /// For a skip: why (`cannot tell`, `both fail`, `video broken`, ...).
    #[serde(default)]
    pub skip_reason: Option<String>,
    /// Milliseconds from showing to answering.
    pub response_ms: i64,
    /// A key the client made for this answer, the same on every retry (1 to 100 characters).
    pub idempotency_key: String,
}

/// What a submit returns.
#[derive(Debug, Clone, Serialize)]
pub struct Submitted {
    /// The stored label.
    pub label_id: i64,
    /// y as stored (`None` for a skip).
    pub y: Option<f64>,
    /// It came after the lease expired (stored all the same).
    pub late: bool,
    /// This key was stored before; nothing new was written.
    pub replayed: bool,
    /// Until when `undo` works, epoch ms.
    pub undo_until_ms: i64,
    /// For practice pairs: was it right, and what was expected (`left`, `right`, `equal`).
    pub feedback: Option<Feedback>,
}

/// Practice feedback.
#[derive(Debug, Clone, Serialize)]
pub struct Feedback {
    /// The answer matched the known one.
    pub correct: bool,
    /// The known answer in screen terms.
    pub expected: Choice,
}

/// The display order of `pair_id` for `annotator_id`: a fixed coin flip per (annotator,
/// pair), so a reload shows the same order and different annotators see different ones.
pub fn shown_for(annotator_id: i64, pair_id: i64) -> Shown {
    let mut s = (annotator_id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (pair_id as u64);
    if splitmix64(&mut s) & 1 == 0 { Shown::ALeft } else { Shown::BLeft }
}

/// One of an annotator's own labels, as they may see it: what they answered and when,
/// nothing about the pair (its kind, a gold answer, what it repeats, the segments): an
/// annotator who could tell gold pairs apart could fix those answers with the undo.
#[derive(Debug, Clone, Serialize)]
pub struct MyLabel {
    /// The label.
    pub id: i64,
    /// The project.
    pub project_id: i64,
    /// The pair it answers.
    pub pair_id: i64,
    /// The answer as given (left and right as they were shown).
    pub choice: Choice,
    /// Why skipped.
    pub skip_reason: Option<String>,
    /// Time taken.
    pub response_ms: i64,
    /// Given, epoch ms.
    pub created_ms: i64,
}

impl App {
    /// An annotator's own labels, without anything that tells pairs apart.
    pub async fn my_labels(&self, user: &UserRow) -> AppResult<Vec<MyLabel>> {
        Ok(self
            .store
            .labels_of(user.id)
            .await?
            .into_iter()
            .map(|l| MyLabel {
                id: l.id,
                project_id: l.project_id,
                pair_id: l.pair_id,
                choice: Choice::of(l.y, l.shown),
                skip_reason: l.skip_reason,
                response_ms: l.response_ms,
                created_ms: l.created_ms,
            })
            .collect())
    }

    /// Checks that `user` may work on `project_id` and returns the project (annotators only
    /// on the project their invite is for; staff on any).
    pub async fn project_for(&self, user: &UserRow, project_id: i64) -> AppResult<ProjectRow> {
        if !may_work_on(user, project_id) {
            return Err(AppError::NotFound(format!("project {project_id} not found")));
        }
        Ok(self.store.project(project_id).await?)
    }

    /// Leases and draws the next pair for `user`; `exclude` are pairs the client holds (at
    /// most 20). With no work left, the progress carries the completion code.
    pub async fn next_pair(&self, user: &UserRow, project_id: i64, exclude: &[i64]) -> AppResult<Next> {
        if exclude.len() > 20 {
            return Err(AppError::Invalid("exclude holds at most 20 pair ids".into()));
        }
        let project = self.project_for(user, project_id).await?;
        if project.status != "ready" {
            return Err(AppError::Conflict(format!(
                "project {} is {} and has no work yet",
                project.id, project.status
            )));
        }
        let roll: f64 = rand::random();
        let shown = move |pair_id: i64| shown_for(user.id, pair_id);
        let mut lease = self.store.next_pair(&project, user.id, exclude, roll, &shown).await?;
        if lease.is_none() {
            lease = self.refill_and_retry(&project, user, exclude, roll).await?;
        }
        let pair = match lease {
            Some(l) => Some(self.show(&project, &l).await?),
            None => None,
        };
        let progress = self.progress(&project, user, pair.is_none()).await?;
        Ok(Next { pair, progress })
    }

    async fn refill_and_retry(
        &self,
        project: &ProjectRow,
        user: &UserRow,
        exclude: &[i64],
        roll: f64,
    ) -> AppResult<Option<LeaseRow>> {
        let _one_at_a_time = self.refill.lock().await;
        let shown = move |pair_id: i64| shown_for(user.id, pair_id);
        // Another request may have refilled while this one waited.
        if let Some(l) = self.store.next_pair(project, user.id, exclude, roll, &shown).await? {
            return Ok(Some(l));
        }
        let pairs = self.store.query_pair_count(project.id).await?;
        if pairs as usize >= self.config.max_query_pairs {
            return Ok(None);
        }
        let seed = (project.id as u64) << 32 | pairs as u64;
        self.add_query_pairs(project, self.config.refill_pairs, seed).await?;
        Ok(self.store.next_pair(project, user.id, exclude, roll, &shown).await?)
    }

    /// The frames of segments `a` and `b` of `project`'s dataset, drawn by its environment.
    pub(super) async fn segment_views(
        &self,
        project: &ProjectRow,
        a: (i64, i64),
        b: (i64, i64),
    ) -> AppResult<(SegmentView, SegmentView)> {
        let dataset_id =
            project.dataset_id.ok_or_else(|| AppError::Conflict("project has no dataset".into()))?;
        let ds = self.dataset(dataset_id).await?;
        let env = project.settings.env.as_deref().ok_or_else(|| {
            AppError::Conflict("this project has no built-in environment to draw its segments".into())
        })?;
        // A Gymnasium robot is drawn by a Python worker: off the async threads.
        let (pool, env) = (self.draw.clone(), env.to_string());
        tokio::task::spawn_blocking(move || {
            let va = segment_view(&pool, &env, &ds, a.0 as usize, a.1 as usize)?;
            let vb = segment_view(&pool, &env, &ds, b.0 as usize, b.1 as usize)?;
            AppResult::Ok((va, vb))
        })
        .await
        .map_err(|e| AppError::Internal(format!("drawing the segments: {e}")))?
    }

    async fn show(&self, project: &ProjectRow, l: &LeaseRow) -> AppResult<ShownPair> {
        let (va, vb) = self.segment_views(project, l.pair.a, l.pair.b).await?;
        let (left, right) = if l.shown == Shown::BLeft { (vb, va) } else { (va, vb) };
        Ok(ShownPair {
            pair_id: l.pair.id,
            lease_id: l.id,
            practice: l.pair.kind == PairKind::Practice,
            expires_ms: l.expires_ms,
            left,
            right,
        })
    }

    async fn progress(&self, project: &ProjectRow, user: &UserRow, finished: bool) -> AppResult<Progress> {
        let (done, practice_done, skipped) = self.store.label_counts(project.id, user.id).await?;
        Ok(Progress {
            done: done as usize,
            skipped: skipped as usize,
            practice_done: practice_done as usize,
            practice_total: project.settings.practice_pairs,
            completion_code: finished.then(|| project.settings.completion_code.clone()),
        })
    }

    /// The progress shown when no work is left, with the completion code.
    pub async fn finished(&self, user: &UserRow, project_id: i64) -> AppResult<Progress> {
        let project = self.project_for(user, project_id).await?;
        self.progress(&project, user, true).await
    }

    /// Stores `user`'s label.
    pub async fn submit(&self, user: &UserRow, req: &SubmitRequest) -> AppResult<Submitted> {
        if req.idempotency_key.is_empty() || req.idempotency_key.len() > 100 {
            return Err(AppError::Invalid("idempotency_key must be 1 to 100 characters".into()));
        }
        if !(0..=86_400_000).contains(&req.response_ms) {
            return Err(AppError::Invalid(format!(
                "response_ms = {} is not a plausible time",
                req.response_ms
            )));
        }
        if req.skip_reason.as_ref().is_some_and(|r| r.len() > 500) {
            return Err(AppError::Invalid("skip_reason is longer than 500 characters".into()));
        }
        // Who may label now, not who could when the pair was leased: a member removed since
        // (or made a viewer) holds no lease that still counts.
        self.check_access(user, Owned::Pair, req.pair_id, Need::Work(MemberRole::Editor)).await?;
        let pair = self.store.pair(req.pair_id).await?;
        let out = self
            .store
            .submit_label(&Submit {
                pair_id: req.pair_id,
                annotator_id: user.id,
                choice: req.choice,
                skip_reason: req.skip_reason.clone(),
                response_ms: req.response_ms,
                idempotency_key: req.idempotency_key.clone(),
            })
            .await?;
        let replayed = matches!(out, crate::store::SubmitOutcome::Replayed(_));
        if !replayed && pair.kind != PairKind::Practice {
            self.after_label(pair.project_id).await;
        }
        let l = out.label();
        let feedback = match (pair.kind, pair.gold_y) {
            (PairKind::Practice, Some(gy)) => Some(practice_feedback(l, gy)),
            _ => None,
        };
        Ok(Submitted {
            label_id: l.id,
            y: l.y,
            late: l.late,
            replayed,
            undo_until_ms: l.created_ms + self.config.undo_window_ms,
            feedback,
        })
    }

    /// Takes back `user`'s label `label_id` (within the undo window) and shows its pair again.
    pub async fn undo(&self, user: &UserRow, label_id: i64) -> AppResult<ShownPair> {
        let l = self.store.label(label_id).await?;
        if l.annotator_id != user.id {
            return Err(AppError::NotFound(format!("label {label_id} not found")));
        }
        self.check_access(user, Owned::Project, l.project_id, Need::Work(MemberRole::Editor)).await?;
        let project = self.store.project(l.project_id).await?;
        let out = self
            .store
            .undo_label(label_id, user.id, self.config.undo_window_ms, project.settings.lease_ms)
            .await?;
        self.show(&project, &out.lease).await
    }
}

/// Annotators work only on the project their invite is for; staff on any.
fn may_work_on(user: &UserRow, project_id: i64) -> bool {
    user.role != crate::store::Role::Annotator || user.project_id == Some(project_id)
}

fn practice_feedback(l: &LabelRow, gold_y: f64) -> Feedback {
    Feedback { correct: l.y == Some(gold_y), expected: Choice::of(Some(gold_y), l.shown) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shown_order_is_fixed_per_pair_and_varies_across_annotators() {
        assert_eq!(shown_for(3, 10), shown_for(3, 10));
        let orders: std::collections::HashSet<_> = (0..64).map(|a| shown_for(a, 10)).collect();
        assert_eq!(orders.len(), 2);
        let b_left = (0..1000).filter(|&p| shown_for(7, p) == Shown::BLeft).count();
        assert!((430..570).contains(&b_left), "{b_left}");
    }

    #[test]
    fn choices_map_to_y_through_the_shown_order() {
        assert_eq!(Choice::Left.y(Shown::ALeft), Some(0.0));
        assert_eq!(Choice::Left.y(Shown::BLeft), Some(1.0));
        assert_eq!(Choice::Right.y(Shown::ALeft), Some(1.0));
        assert_eq!(Choice::Right.y(Shown::BLeft), Some(0.0));
        assert_eq!(Choice::Equal.y(Shown::BLeft), Some(0.5));
        assert_eq!(Choice::Skip.y(Shown::ALeft), None);
        // Choice::of inverts it, and a soft y leans to a side.
        for shown in [Shown::ALeft, Shown::BLeft] {
            for c in [Choice::Left, Choice::Right, Choice::Equal, Choice::Skip] {
                assert_eq!(Choice::of(c.y(shown), shown), c);
            }
        }
        assert_eq!(Choice::of(Some(0.8), Shown::ALeft), Choice::Right);
    }
}

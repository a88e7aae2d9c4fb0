//! The label browser: a project's labeled pairs with every answer given to them, filterable
//! by annotator, pair kind, how far the annotators agree and whether the newest reward model
//! agrees with them (its members' mean P(B ≻ A) and their spread), a page at a time; and the
//! frames of one pair in stored order (A, B) so the page can play it in place.

use super::frames::SegmentView;
use super::{App, AppError, AppResult};
use crate::data::labels::{Choice, Segment, Shown};
use crate::learn::reward::RewardEnsemble;
use crate::store::{LabelRow, PairKind, PairRow, RewardVersionRow};
use serde::Serialize;
use std::collections::BTreeMap;

/// Pairs on one page of the browser.
pub const PAGE_PAIRS: usize = 50;
/// The most labeled pairs the reward model scores for one request (a filter on the model
/// reads every labeled pair; beyond this the oldest are left out and the page says so).
pub const MAX_SCORED_PAIRS: usize = 20_000;

/// How far a pair's annotators agree.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Agreement {
    /// One answer (skips left out).
    Single,
    /// Two or more answers, all the same.
    Unanimous,
    /// Two or more answers that differ.
    Split,
}

/// What the model says of a pair against the crowd.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelFilter {
    /// The model's preferred side is not the crowd's (ties and skips left out).
    Disagrees,
    /// The model's members disagree among themselves (spread of P at least 0.15).
    Uncertain,
}

/// The browser's query (`?annotator=&kind=&agreement=&model=&page=`); an empty field (a
/// select left on "any") filters nothing.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LabelFilter {
    /// Only pairs this annotator answered.
    pub annotator: Option<i64>,
    /// Only this kind.
    pub kind: Option<PairKind>,
    /// Only this agreement.
    pub agreement: Option<Agreement>,
    /// Only pairs where the model does this.
    pub model: Option<ModelFilter>,
    /// Page, from 1.
    pub page: usize,
}

impl LabelFilter {
    /// From a query's fields; an unknown field or value is refused by name.
    pub fn parse<'a>(fields: impl IntoIterator<Item = (&'a str, &'a str)>) -> AppResult<LabelFilter> {
        let mut f = LabelFilter { page: 1, ..Default::default() };
        let bad = |k: &str, v: &str, want: &str| AppError::Invalid(format!("{k} = {v:?}: must be {want}"));
        for (k, v) in fields {
            let v = v.trim();
            if v.is_empty() {
                continue;
            }
            match k {
                "annotator" => f.annotator = Some(v.parse().map_err(|_| bad(k, v, "a user id"))?),
                "kind" => {
                    f.kind = Some(
                        [PairKind::Query, PairKind::Gold, PairKind::Practice, PairKind::Repeat]
                            .into_iter()
                            .find(|p| p.as_str() == v)
                            .ok_or_else(|| bad(k, v, "query, gold, practice or repeat"))?,
                    )
                }
                "agreement" => {
                    f.agreement = Some(match v {
                        "single" => Agreement::Single,
                        "unanimous" => Agreement::Unanimous,
                        "split" => Agreement::Split,
                        _ => return Err(bad(k, v, "single, unanimous or split")),
                    })
                }
                "model" => {
                    f.model = Some(match v {
                        "disagrees" => ModelFilter::Disagrees,
                        "uncertain" => ModelFilter::Uncertain,
                        _ => return Err(bad(k, v, "disagrees or uncertain")),
                    })
                }
                "page" => {
                    f.page = v
                        .parse()
                        .ok()
                        .filter(|p| (1..=1_000_000).contains(p))
                        .ok_or_else(|| bad(k, v, "1 or more"))?
                }
                _ => {
                    return Err(AppError::Invalid(format!(
                        "unknown field {k:?} (annotator, kind, agreement, model, page)"
                    )));
                }
            }
        }
        Ok(f)
    }
}

/// One answer to a pair.
#[derive(Debug, Clone, Serialize)]
pub struct Answer {
    /// The annotator as the researcher knows them.
    pub who: String,
    /// Their user id.
    pub annotator_id: i64,
    /// `A`, `B`, `equal` or `skip`, in stored order (whatever side it was shown on).
    pub answer: &'static str,
    /// The skip's reason.
    pub skip_reason: Option<String>,
    /// Response time, seconds.
    pub seconds: f64,
    /// Submitted after the lease ran out.
    pub late: bool,
}

/// A labeled pair as the browser lists it.
#[derive(Debug, Clone, Serialize)]
pub struct BrowsedPair {
    /// The pair.
    pub pair: PairRow,
    /// Its answers, oldest first.
    pub answers: Vec<Answer>,
    /// Agreement among the answers (skips left out); `None` with no answer.
    pub agreement: Option<Agreement>,
    /// The crowd's mean y (0: A better, 1: B better); `None` with no answer.
    pub crowd_y: Option<f64>,
    /// The model's members' mean P(B ≻ A) and their standard deviation.
    pub model: Option<(f64, f64)>,
}

/// One page of the browser.
#[derive(Debug, Clone, Serialize)]
pub struct LabelBrowser {
    /// The pairs of this page.
    pub pairs: Vec<BrowsedPair>,
    /// Pairs the filter matched.
    pub matched: usize,
    /// Labeled pairs in the project.
    pub labeled: usize,
    /// This page and the number of pages.
    pub page: usize,
    /// Pages.
    pub pages: usize,
    /// The reward version that scored the pairs.
    pub version: Option<RewardVersionRow>,
    /// Labeled pairs the model did not score (over [`MAX_SCORED_PAIRS`]).
    pub unscored: usize,
    /// The annotators who answered, for the filter (id, as shown).
    pub annotators: Vec<(i64, String)>,
}

fn answer_of(l: &LabelRow) -> &'static str {
    // Stored order: y is P(B ≻ A) whichever side B was shown on.
    match Choice::of(l.y, Shown::ALeft) {
        Choice::Left => "A",
        Choice::Right => "B",
        Choice::Equal => "equal",
        Choice::Skip => "skip",
    }
}

fn agreement_of(answers: &[Answer]) -> Option<Agreement> {
    let given: Vec<&str> = answers.iter().map(|a| a.answer).filter(|a| *a != "skip").collect();
    match given.as_slice() {
        [] => None,
        [_] => Some(Agreement::Single),
        [first, rest @ ..] if rest.iter().all(|a| a == first) => Some(Agreement::Unanimous),
        _ => Some(Agreement::Split),
    }
}

impl BrowsedPair {
    /// The model's side differs from the crowd's (neither a tie).
    pub fn model_disagrees(&self) -> bool {
        match (self.crowd_y, self.model) {
            (Some(y), Some((p, _))) if y != 0.5 && p != 0.5 => (y > 0.5) != (p > 0.5),
            _ => false,
        }
    }
}

impl App {
    /// One page of project `project_id`'s labeled pairs under `f`.
    pub async fn label_browser(&self, project_id: i64, f: &LabelFilter) -> AppResult<LabelBrowser> {
        let project = self.store.project(project_id).await?;
        let kind = f.kind;
        let people = self.people(project_id).await?;
        let who = |id: i64| people.get(&id).map_or_else(|| format!("user {id}"), |p| p.shown());
        let pairs: BTreeMap<i64, PairRow> =
            self.store.pairs(project_id).await?.into_iter().map(|p| (p.id, p)).collect();
        let mut by_pair: BTreeMap<i64, Vec<Answer>> = BTreeMap::new();
        let mut annotators: BTreeMap<i64, String> = BTreeMap::new();
        for l in self.store.labels(project_id).await? {
            annotators.entry(l.annotator_id).or_insert_with(|| who(l.annotator_id));
            by_pair.entry(l.pair_id).or_default().push(Answer {
                who: who(l.annotator_id),
                annotator_id: l.annotator_id,
                answer: answer_of(&l),
                skip_reason: l.skip_reason.clone(),
                seconds: l.response_ms as f64 / 1000.0,
                late: l.late,
            });
        }
        let labeled = by_pair.len();
        // Newest pairs first.
        let mut rows: Vec<BrowsedPair> = by_pair
            .into_iter()
            .rev()
            .filter_map(|(id, answers)| {
                let pair = pairs.get(&id)?.clone();
                let given: Vec<f64> = answers
                    .iter()
                    .filter_map(|a| match a.answer {
                        "A" => Some(0.0),
                        "B" => Some(1.0),
                        "equal" => Some(0.5),
                        _ => None,
                    })
                    .collect();
                let crowd_y = (!given.is_empty()).then(|| given.iter().sum::<f64>() / given.len() as f64);
                Some(BrowsedPair { agreement: agreement_of(&answers), pair, answers, crowd_y, model: None })
            })
            .filter(|p| f.annotator.is_none_or(|a| p.answers.iter().any(|x| x.annotator_id == a)))
            .filter(|p| kind.is_none_or(|k| p.pair.kind == k))
            .filter(|p| f.agreement.is_none_or(|a| p.agreement == Some(a)))
            .collect();
        let version = self.store.reward_versions(project_id).await?.into_iter().last();
        let per_page = PAGE_PAIRS;
        let page = f.page.max(1);
        // The model scores every matched pair when it filters, else only this page's.
        let mut unscored = 0;
        if let (Some(v), Some(dataset_id)) = (&version, project.dataset_id) {
            let scored: Vec<usize> = if f.model.is_some() {
                unscored = rows.len().saturating_sub(MAX_SCORED_PAIRS);
                (0..rows.len().min(MAX_SCORED_PAIRS)).collect()
            } else {
                ((page - 1) * per_page..(page * per_page).min(rows.len())).collect()
            };
            let segs: Vec<(Segment, Segment)> = scored
                .iter()
                .map(|&i| {
                    let p = &rows[i].pair;
                    let seg =
                        |(s, l): (i64, i64)| Segment { start: s.max(0) as usize, len: l.max(0) as usize };
                    (seg(p.a), seg(p.b))
                })
                .collect();
            let ds = self.dataset(dataset_id).await?;
            let dir = self.data_path(&v.path)?;
            let probs = tokio::task::spawn_blocking(move || {
                let model = RewardEnsemble::load(&dir, None).map_err(|e| AppError::Invalid(e.to_string()))?;
                model.member_probabilities(&ds, &segs).map_err(|e| AppError::Invalid(e.to_string()))
            })
            .await
            .map_err(|e| AppError::Internal(e.to_string()))??;
            for (i, members) in scored.into_iter().zip(probs) {
                let n = members.len().max(1) as f64;
                let mean = members.iter().sum::<f64>() / n;
                let sd = (members.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / n).sqrt();
                rows[i].model = Some((mean, sd));
            }
        }
        match f.model {
            Some(ModelFilter::Disagrees) => rows.retain(BrowsedPair::model_disagrees),
            Some(ModelFilter::Uncertain) => {
                rows.retain(|p| p.model.is_some_and(|(_, sd)| sd >= 0.15));
                rows.sort_by(|a, b| b.model.map(|m| m.1).partial_cmp(&a.model.map(|m| m.1)).expect("finite"));
            }
            None => {}
        }
        let matched = rows.len();
        let pages = matched.div_ceil(per_page).max(1);
        let pairs = rows.into_iter().skip((page - 1) * per_page).take(per_page).collect();
        Ok(LabelBrowser {
            pairs,
            matched,
            labeled,
            page,
            pages,
            version,
            unscored,
            annotators: annotators.into_iter().collect(),
        })
    }

    /// Pair `pair_id`'s two segments in stored order (A, B), for the browser's player.
    pub async fn pair_frames(&self, project_id: i64, pair_id: i64) -> AppResult<(SegmentView, SegmentView)> {
        let project = self.store.project(project_id).await?;
        let pair = self.store.pair(pair_id).await?;
        if pair.project_id != project_id {
            return Err(AppError::NotFound(format!("pair {pair_id} not found in project {project_id}")));
        }
        self.segment_views(&project, pair.a, pair.b).await
    }
}

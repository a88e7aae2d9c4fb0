//! The label browser: a project's labeled pairs with every answer given to them, filterable
//! by annotator, pair kind, how far the annotators agree and whether the newest reward model
//! agrees with them (its members' mean P(B ≻ A) and their spread), a page at a time; and the
//! frames of one pair in stored order (A, B) so the page can play it in place.
//!
//! The cost of a page does not grow with the project (issue 37): filters, sort and paging run
//! in SQL on the label tallies, only the page's answers are read, and the model's scores are
//! the ones its job stored. Pairs labeled after the newest version are scored here, a page at
//! a time, and stored as that version's scores; the model filters see a pair once it is scored.

use super::frames::SegmentView;
use super::{App, AppError, AppResult};
use crate::data::labels::{Choice, Segment, Shown};
use crate::learn::reward::RewardEnsemble;
use crate::store::{BrowseFilter, LabelRow, PairKind, PairRow, PairTally, RewardVersionRow};
use serde::Serialize;
use std::collections::BTreeMap;

pub use crate::store::{Agreement, ModelFilter};

/// Pairs on one page of the browser.
pub const PAGE_PAIRS: usize = 50;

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
    /// Labeled pairs the newest version has no stored score for (labeled after it, on no page
    /// viewed since): the model filters leave them out until they are scored.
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

impl BrowsedPair {
    /// The model's side differs from the crowd's (neither a tie).
    pub fn model_disagrees(&self) -> bool {
        match (self.crowd_y, self.model) {
            (Some(y), Some((p, _))) if y != 0.5 && p != 0.5 => (y > 0.5) != (p > 0.5),
            _ => false,
        }
    }

    fn of(t: PairTally, answers: Vec<Answer>) -> BrowsedPair {
        let votes = t.n_a + t.n_b + t.n_eq;
        let agreement = match votes {
            0 => None,
            1 => Some(Agreement::Single),
            m if t.n_a == m || t.n_b == m || t.n_eq == m => Some(Agreement::Unanimous),
            _ => Some(Agreement::Split),
        };
        // The crowd's mean y: A counts 0, B 1, equal 0.5.
        let crowd_y = (votes > 0).then(|| (t.n_b as f64 + 0.5 * t.n_eq as f64) / votes as f64);
        BrowsedPair { pair: t.pair, answers, agreement, crowd_y, model: t.score }
    }
}

impl App {
    /// One page of project `project_id`'s labeled pairs under `f`.
    pub async fn label_browser(&self, project_id: i64, f: &LabelFilter) -> AppResult<LabelBrowser> {
        let project = self.store.project(project_id).await?;
        let version = self.store.latest_reward_version(project_id).await?;
        let per_page = PAGE_PAIRS;
        let mut page = f.page.max(1);
        let filter = BrowseFilter {
            annotator: f.annotator,
            kind: f.kind,
            agreement: f.agreement,
            model: f.model,
            version: version.as_ref().map(|v| v.id),
        };
        let browse = |page: usize| {
            self.store.browse_pairs(project_id, &filter, ((page - 1) * per_page) as i64, per_page as i64)
        };
        let (mut tallies, matched) = browse(page).await?;
        // A page past the last (an old link, a filter that now matches fewer) is the last.
        let last = (matched as usize).div_ceil(per_page).max(1);
        if page > last {
            page = last;
            tallies = browse(page).await?.0;
        }
        let labeled = self.store.labeled_pair_count(project_id).await? as usize;
        let unscored = match &version {
            Some(v) => labeled.saturating_sub(self.store.scored_pair_count(v.id).await? as usize),
            None => 0,
        };
        let people = self.people(project_id).await?;
        let who = |id: i64| people.get(&id).map_or_else(|| format!("user {id}"), |p| p.shown());
        let ids: Vec<i64> = tallies.iter().map(|t| t.pair.id).collect();
        let mut by_pair: BTreeMap<i64, Vec<Answer>> = BTreeMap::new();
        for l in self.store.labels_of_pairs(&ids).await? {
            by_pair.entry(l.pair_id).or_default().push(Answer {
                who: who(l.annotator_id),
                annotator_id: l.annotator_id,
                answer: answer_of(&l),
                skip_reason: l.skip_reason.clone(),
                seconds: l.response_ms as f64 / 1000.0,
                late: l.late,
            });
        }
        let mut pairs: Vec<BrowsedPair> = tallies
            .into_iter()
            .map(|t| {
                let answers = by_pair.remove(&t.pair.id).unwrap_or_default();
                BrowsedPair::of(t, answers)
            })
            .collect();
        // This page's pairs that the newest version has not scored (labeled after it): scored
        // now, a page at most, and stored as that version's, so each is scored once.
        if let (Some(v), Some(dataset_id)) = (&version, project.dataset_id) {
            let missing: Vec<usize> = (0..pairs.len()).filter(|&i| pairs[i].model.is_none()).collect();
            if !missing.is_empty() {
                let seg = |(s, l): (i64, i64)| Segment { start: s.max(0) as usize, len: l.max(0) as usize };
                let segs: Vec<(Segment, Segment)> =
                    missing.iter().map(|&i| (seg(pairs[i].pair.a), seg(pairs[i].pair.b))).collect();
                let ds = self.dataset(dataset_id).await?;
                let dir = self.data_path(&v.path)?;
                let probs = tokio::task::spawn_blocking(move || {
                    let model =
                        RewardEnsemble::load(&dir, None).map_err(|e| AppError::Invalid(e.to_string()))?;
                    model.member_probabilities(&ds, &segs).map_err(|e| AppError::Invalid(e.to_string()))
                })
                .await
                .map_err(|e| AppError::Internal(e.to_string()))??;
                let mut scores = Vec::with_capacity(missing.len());
                for (i, members) in missing.into_iter().zip(probs) {
                    let (mean, sd) = mean_sd(&members);
                    pairs[i].model = Some((mean, sd));
                    scores.push((pairs[i].pair.id, mean, sd));
                }
                // A view that cannot store them still shows them (the next load scores again).
                if let Err(e) = self.store.add_pair_scores(v.id, &scores).await {
                    tracing::warn!(
                        "label browser: storing version {}'s scores of {} pairs: {e}",
                        v.id,
                        scores.len()
                    );
                }
            }
        }
        let annotators =
            self.store.tallied_annotators(project_id).await?.into_iter().map(|id| (id, who(id))).collect();
        let matched = matched as usize;
        Ok(LabelBrowser {
            pairs,
            matched,
            labeled,
            page,
            pages: matched.div_ceil(per_page).max(1),
            version,
            unscored,
            annotators,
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

/// The members' mean P(B ≻ A) and their (population) standard deviation.
pub fn mean_sd(members: &[f64]) -> (f64, f64) {
    let n = members.len().max(1) as f64;
    let mean = members.iter().sum::<f64>() / n;
    let sd = (members.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / n).sqrt();
    (mean, sd)
}

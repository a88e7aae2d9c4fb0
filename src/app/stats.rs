//! The researcher's dashboard numbers: throughput, coverage, per-annotator quality (gold
//! accuracy, consistency on repeats, position bias), and agreement between annotators
//! (Fleiss' kappa on pairs with exactly k labels, Krippendorff's alpha on all pairs with two
//! or more). Computed from the stored labels; labels are few enough (thousands) for that.

use crate::store::{LabelRow, PairKind};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};

/// A project's dashboard.
#[derive(Debug, Clone, Serialize)]
pub struct ProjectStats {
    /// Crowd answers: labels with an answer on every pair but practice ones, the one count
    /// that reward versions (`label_count`), automatic retraining and the exports use.
    pub answers: usize,
    /// Of `answers`, those on query pairs.
    pub query_answers: usize,
    /// Labels and skips on query pairs.
    pub labels: usize,
    /// Skips on every pair but practice ones (not in `answers`).
    pub skips: usize,
    /// Answers to practice pairs (not crowd data; not in `answers`).
    pub practice: usize,
    /// Labels that came after their lease expired.
    pub late: usize,
    /// Query pairs.
    pub query_pairs: usize,
    /// Query pairs with at least k labels (skips excluded).
    pub complete_pairs: usize,
    /// Labels per hour over the last 24 hours, oldest first: `(hour start ms, count)`.
    pub per_hour: Vec<(i64, usize)>,
    /// Per annotator.
    pub annotators: Vec<AnnotatorStats>,
    /// Fleiss' kappa over query pairs with exactly k labels (`None` with fewer than 2 such).
    pub fleiss_kappa: Option<f64>,
    /// Krippendorff's alpha (nominal) over query pairs with 2+ labels.
    pub krippendorff_alpha: Option<f64>,
    /// Share of decided labels (not equal, not skip) that picked the left side.
    pub left_share: Option<f64>,
    /// z of `left_share` against 0.5 (|z| > 2: position bias).
    pub left_z: Option<f64>,
}

/// One annotator's numbers.
#[derive(Debug, Clone, Serialize)]
pub struct AnnotatorStats {
    /// User id.
    pub annotator_id: i64,
    /// Labels and skips, practice excluded.
    pub labels: usize,
    /// Skips.
    pub skips: usize,
    /// Median response time.
    pub median_response_ms: Option<i64>,
    /// Labels per hour between their first and last label.
    pub per_hour: Option<f64>,
    /// Gold pairs answered and answered right.
    pub gold: (usize, usize),
    /// Repeats answered and answered consistently.
    pub repeats: (usize, usize),
    /// Share of decided labels that picked the left side.
    pub left_share: Option<f64>,
}

fn picked_left(l: &LabelRow) -> Option<bool> {
    match l.y {
        Some(y) if y == 0.0 || y == 1.0 => {
            Some(crate::store::Choice::of(l.y, l.shown) == crate::store::Choice::Left)
        }
        _ => None,
    }
}

fn category(y: f64) -> usize {
    if y < 0.25 {
        0
    } else if y > 0.75 {
        2
    } else {
        1
    }
}

/// Computes the dashboard of one project from its labels; `k` is its labels per pair and
/// `query_pairs` its number of query pairs.
pub fn project_stats(labels: &[LabelRow], k: usize, query_pairs: usize, now_ms: i64) -> ProjectStats {
    let work: Vec<&LabelRow> = labels.iter().filter(|l| l.kind != PairKind::Practice).collect();
    let queries: Vec<&LabelRow> = work.iter().copied().filter(|l| l.kind == PairKind::Query).collect();
    let hour = 3_600_000;
    let start = (now_ms / hour - 23) * hour;
    let mut per_hour: Vec<(i64, usize)> = (0..24).map(|i| (start + i * hour, 0)).collect();
    for l in &queries {
        if l.created_ms >= start {
            let i = ((l.created_ms - start) / hour) as usize;
            if let Some(b) = per_hour.get_mut(i) {
                b.1 += 1;
            }
        }
    }
    // Categories per query pair (skips are not votes).
    let mut votes: BTreeMap<i64, Vec<usize>> = BTreeMap::new();
    for l in &queries {
        if let Some(y) = l.y {
            votes.entry(l.pair_id).or_default().push(category(y));
        }
    }
    let complete_pairs = votes.values().filter(|v| v.len() >= k).count();
    let exact: Vec<&Vec<usize>> = votes.values().filter(|v| v.len() == k).collect();
    let fleiss_kappa = if k >= 2 && exact.len() >= 2 { fleiss(&exact, k) } else { None };
    let multi: Vec<&Vec<usize>> = votes.values().filter(|v| v.len() >= 2).collect();
    let krippendorff_alpha = krippendorff_nominal(&multi);
    let decided: Vec<bool> = queries.iter().filter_map(|l| picked_left(l)).collect();
    let (left_share, left_z) = share_z(&decided);
    // Per annotator.
    let mut by: BTreeMap<i64, Vec<&LabelRow>> = BTreeMap::new();
    for l in &work {
        by.entry(l.annotator_id).or_default().push(l);
    }
    let first_label: HashMap<(i64, i64), f64> =
        labels.iter().filter_map(|l| l.y.map(|y| ((l.annotator_id, l.pair_id), y))).collect();
    let annotators = by
        .into_iter()
        .map(|(id, ls)| {
            let mut rts: Vec<i64> = ls.iter().map(|l| l.response_ms).collect();
            rts.sort_unstable();
            let span = ls.iter().map(|l| l.created_ms).max().unwrap_or(0)
                - ls.iter().map(|l| l.created_ms).min().unwrap_or(0);
            let gold: Vec<bool> = ls
                .iter()
                .filter(|l| l.kind == PairKind::Gold)
                .filter_map(|l| Some(l.y? == l.gold_y?))
                .collect();
            let repeats: Vec<bool> = ls
                .iter()
                .filter(|l| l.kind == PairKind::Repeat)
                .filter_map(|l| {
                    let orig = first_label.get(&(id, l.repeat_of?))?;
                    // A repeat shows the segments swapped: consistent means y' = 1 - y.
                    Some((l.y? - (1.0 - orig)).abs() < 1e-9)
                })
                .collect();
            let left: Vec<bool> = ls.iter().filter_map(|l| picked_left(l)).collect();
            AnnotatorStats {
                annotator_id: id,
                labels: ls.len(),
                skips: ls.iter().filter(|l| l.y.is_none()).count(),
                median_response_ms: rts.get(rts.len() / 2).copied(),
                per_hour: (span > 60_000).then(|| ls.len() as f64 / (span as f64 / hour as f64)),
                gold: (gold.len(), gold.iter().filter(|&&c| c).count()),
                repeats: (repeats.len(), repeats.iter().filter(|&&c| c).count()),
                left_share: share_z(&left).0,
            }
        })
        .collect();
    ProjectStats {
        answers: work.iter().filter(|l| l.y.is_some()).count(),
        query_answers: queries.iter().filter(|l| l.y.is_some()).count(),
        labels: queries.len(),
        skips: work.iter().filter(|l| l.y.is_none()).count(),
        practice: labels.iter().filter(|l| l.kind == PairKind::Practice && l.y.is_some()).count(),
        late: work.iter().filter(|l| l.late).count(),
        query_pairs,
        complete_pairs,
        per_hour,
        annotators,
        fleiss_kappa,
        krippendorff_alpha,
        left_share,
        left_z,
    }
}

fn share_z(xs: &[bool]) -> (Option<f64>, Option<f64>) {
    if xs.is_empty() {
        return (None, None);
    }
    let n = xs.len() as f64;
    let p = xs.iter().filter(|&&b| b).count() as f64 / n;
    (Some(p), Some((p - 0.5) / (0.25 / n).sqrt()))
}

/// Fleiss' kappa: items each rated by exactly `n` raters into 3 categories.
pub fn fleiss(items: &[&Vec<usize>], n: usize) -> Option<f64> {
    let n_f = n as f64;
    let mut p_j = [0.0f64; 3];
    let mut p_bar = 0.0;
    for it in items {
        let mut c = [0.0f64; 3];
        for &v in it.iter() {
            c[v] += 1.0;
        }
        for j in 0..3 {
            p_j[j] += c[j];
        }
        p_bar += (c.iter().map(|x| x * x).sum::<f64>() - n_f) / (n_f * (n_f - 1.0));
    }
    let total = items.len() as f64 * n_f;
    p_bar /= items.len() as f64;
    let p_e: f64 = p_j.iter().map(|x| (x / total).powi(2)).sum();
    if (1.0 - p_e).abs() < 1e-12 {
        return None;
    }
    Some((p_bar - p_e) / (1.0 - p_e))
}

/// Krippendorff's alpha for nominal data, any number of raters per item (items with fewer
/// than two ratings are not pairable and are left out by the caller).
pub fn krippendorff_nominal(items: &[&Vec<usize>]) -> Option<f64> {
    // Coincidence matrix o[c][k].
    let mut o = [[0.0f64; 3]; 3];
    for it in items {
        let m = it.len() as f64;
        for (i, &a) in it.iter().enumerate() {
            for (j, &b) in it.iter().enumerate() {
                if i != j {
                    o[a][b] += 1.0 / (m - 1.0);
                }
            }
        }
    }
    let n_c: Vec<f64> = (0..3).map(|c| o[c].iter().sum()).collect();
    let n: f64 = n_c.iter().sum();
    if n <= 1.0 {
        return None;
    }
    let d_o: f64 =
        (0..3).flat_map(|c| (0..3).map(move |k| (c, k))).filter(|(c, k)| c != k).map(|(c, k)| o[c][k]).sum();
    let d_e: f64 = (0..3)
        .flat_map(|c| (0..3).map(move |k| (c, k)))
        .filter(|(c, k)| c != k)
        .map(|(c, k)| n_c[c] * n_c[k])
        .sum::<f64>()
        / (n - 1.0);
    if d_e.abs() < 1e-12 {
        return None;
    }
    Some(1.0 - d_o / d_e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fleiss_matches_the_textbook_example_shape() {
        // Perfect agreement: kappa 1; agreement at chance level: about 0.
        let perfect = [vec![0, 0, 0], vec![2, 2, 2], vec![1, 1, 1]];
        let refs: Vec<&Vec<usize>> = perfect.iter().collect();
        assert!((fleiss(&refs, 3).unwrap() - 1.0).abs() < 1e-12);
        assert!((krippendorff_nominal(&refs).unwrap() - 1.0).abs() < 1e-12);
        let mixed = [vec![0, 2, 1], vec![2, 0, 1], vec![1, 2, 0]];
        let refs: Vec<&Vec<usize>> = mixed.iter().collect();
        assert!(fleiss(&refs, 3).unwrap() < 0.0);
        assert!(krippendorff_nominal(&refs).unwrap() < 0.0);
    }

    #[test]
    fn krippendorff_equals_a_hand_computed_value() {
        // Two raters, four items: (0,0) (0,2) (2,2) (2,2). Coincidences: o00=2, o02=o20=1,
        // o22=4; n0=3, n2=5, n=8; alpha = 1 - (n-1) * (o02+o20) / (2 * n0 * n2) = 1 - 7*2/30.
        let items = [vec![0, 0], vec![0, 2], vec![2, 2], vec![2, 2]];
        let refs: Vec<&Vec<usize>> = items.iter().collect();
        let a = krippendorff_nominal(&refs).unwrap();
        assert!((a - (1.0 - 14.0 / 30.0)).abs() < 1e-12, "{a}");
    }

    #[test]
    fn one_count_of_crowd_labels_with_skips_and_practice_apart() {
        use crate::store::Shown;
        let l = |id: i64, kind: PairKind, y: Option<f64>| LabelRow {
            id,
            project_id: 1,
            pair_id: id,
            kind,
            annotator_id: 7,
            y,
            skip_reason: y.is_none().then(|| "unclear".into()),
            shown: Shown::ALeft,
            response_ms: 900,
            idempotency_key: format!("k{id}"),
            late: false,
            created_ms: 0,
            a: (0, 10),
            b: (10, 10),
            gold_y: None,
            repeat_of: None,
        };
        let labels = [
            l(1, PairKind::Query, Some(0.0)),
            l(2, PairKind::Query, Some(1.0)),
            l(3, PairKind::Query, None),
            l(4, PairKind::Gold, Some(0.5)),
            l(5, PairKind::Repeat, Some(1.0)),
            l(6, PairKind::Gold, None),
            l(7, PairKind::Practice, Some(0.0)),
            l(8, PairKind::Practice, None),
        ];
        let s = project_stats(&labels, 1, 3, 0);
        // What a reward version counts (answers on every pair but practice ones): 1, 2, 4, 5.
        assert_eq!((s.answers, s.query_answers, s.skips, s.practice), (4, 2, 2, 1));
    }
}

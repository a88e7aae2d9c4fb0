//! The researcher's dashboard numbers: throughput, coverage, per-annotator quality (gold
//! accuracy, consistency on repeats, position bias), and agreement between annotators
//! (Fleiss' kappa on pairs with exactly k labels, Krippendorff's alpha on all pairs with two
//! or more). Computed from the store's tallies (a few rows per annotator, kind, vote count and
//! hour, kept as labels arrive), so a dashboard costs the same at 100 labels and at 100k. A
//! vote's category is its side in stored order (A, B or equal), as the label browser shows it.

use crate::store::{AnnotatorTally, DashboardTallies, PairKind, VoteTally};
use serde::Serialize;
use std::collections::BTreeMap;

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
    /// Skips on practice pairs (in neither `skips` nor `practice`).
    pub practice_skips: usize,
    /// Labels that came after their lease expired.
    pub late: usize,
    /// Query pairs.
    pub query_pairs: usize,
    /// Query pairs with at least k labels (skips excluded).
    pub complete_pairs: usize,
    /// Crowd labels (as `answers` counts them) per hour over the last 24 hours, oldest first:
    /// `(hour start ms, count)`; they sum to `answers` when every label is that recent.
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
    /// Answers, practice and skips excluded (what `ProjectStats::answers` counts of theirs).
    pub labels: usize,
    /// Skips, practice excluded.
    pub skips: usize,
    /// Median response time of their labels as the crowd (imported labels have none).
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

/// Computes the dashboard of one project from its tallies; `k` is its labels per pair,
/// `query_pairs` its number of query pairs.
pub fn project_stats(t: &DashboardTallies, k: usize, query_pairs: usize, now_ms: i64) -> ProjectStats {
    let hour = 3_600_000;
    let first_hour = now_ms / hour - 23;
    let mut per_hour: Vec<(i64, usize)> = (0..24).map(|i| ((first_hour + i) * hour, 0)).collect();
    for &(h, n) in &t.hours {
        if let Some(b) = per_hour.get_mut((h - first_hour) as usize) {
            b.1 += n as usize;
        }
    }
    let sum = |keep: &dyn Fn(&AnnotatorTally) -> bool, of: &dyn Fn(&AnnotatorTally) -> i64| -> usize {
        t.annotators.iter().filter(|a| keep(a)).map(of).sum::<i64>() as usize
    };
    let work = |a: &AnnotatorTally| a.kind != PairKind::Practice;
    let query = |a: &AnnotatorTally| a.kind == PairKind::Query;
    let answered = |a: &AnnotatorTally| a.labels - a.skips;
    // Agreement over query pairs, from the sums per vote count.
    let k64 = k as i64;
    let complete_pairs = t.votes.iter().filter(|v| v.m >= k64.max(1)).map(|v| v.items).sum::<i64>() as usize;
    let fleiss_kappa = match t.votes.iter().find(|v| v.m == k64) {
        Some(v) if k >= 2 && v.items >= 2 => fleiss_from_sums(v),
        _ => None,
    };
    let multi: Vec<&VoteTally> = t.votes.iter().filter(|v| v.m >= 2 && v.items > 0).collect();
    let krippendorff_alpha = krippendorff_from_sums(&multi);
    let decided = sum(&query, &|a| a.decided);
    let (left_share, left_z) = share_z(sum(&query, &|a| a.left_picks), decided);
    // Per annotator, over every pair but practice ones.
    let mut by: BTreeMap<i64, Vec<&AnnotatorTally>> = BTreeMap::new();
    for a in t.annotators.iter().filter(|a| work(a)) {
        by.entry(a.annotator_id).or_default().push(a);
    }
    let find = |rows: &[(i64, i64, i64)], id: i64| {
        rows.iter().find(|r| r.0 == id).map_or((0, 0), |r| (r.1 as usize, r.2 as usize))
    };
    let annotators = by
        .into_iter()
        .map(|(id, rows)| {
            let labels = rows.iter().map(|a| answered(a)).sum::<i64>() as usize;
            let span = rows.iter().map(|a| a.last_ms).max().unwrap_or(0)
                - rows.iter().map(|a| a.first_ms).min().unwrap_or(0);
            let decided = rows.iter().map(|a| a.decided).sum::<i64>() as usize;
            AnnotatorStats {
                annotator_id: id,
                labels,
                skips: rows.iter().map(|a| a.skips).sum::<i64>() as usize,
                median_response_ms: t.median_response_ms.iter().find(|m| m.0 == id).map(|m| m.1),
                per_hour: (span > 60_000).then(|| labels as f64 / (span as f64 / hour as f64)),
                gold: find(&t.gold, id),
                repeats: find(&t.repeats, id),
                left_share: share_z(rows.iter().map(|a| a.left_picks).sum::<i64>() as usize, decided).0,
            }
        })
        .collect();
    ProjectStats {
        answers: sum(&work, &answered),
        query_answers: sum(&query, &answered),
        labels: sum(&query, &|a| a.labels),
        skips: sum(&work, &|a| a.skips),
        practice: sum(&|a| a.kind == PairKind::Practice, &answered),
        practice_skips: sum(&|a| a.kind == PairKind::Practice, &|a| a.skips),
        late: sum(&work, &|a| a.late),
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

/// The share `hits / n` and its z against 0.5.
fn share_z(hits: usize, n: usize) -> (Option<f64>, Option<f64>) {
    if n == 0 {
        return (None, None);
    }
    let n = n as f64;
    let p = hits as f64 / n;
    (Some(p), Some((p - 0.5) / (0.25 / n).sqrt()))
}

/// Fleiss' kappa from one vote count's sums (every item rated by `v.m` raters into A, B and
/// equal): P̄ = (Σ_i Σ_j c_ij² − N·n) / (N·n·(n − 1)), P_e = Σ_j (Σ_i c_ij / (N·n))².
pub fn fleiss_from_sums(v: &VoteTally) -> Option<f64> {
    let (items, n) = (v.items as f64, v.m as f64);
    if items < 1.0 || n < 2.0 {
        return None;
    }
    let total = items * n;
    let p_bar = ((v.saa + v.sbb + v.see) as f64 - total) / (total * (n - 1.0));
    let p_e: f64 = [v.sa, v.sb, v.se].iter().map(|&s| (s as f64 / total).powi(2)).sum();
    if (1.0 - p_e).abs() < 1e-12 {
        return None;
    }
    Some((p_bar - p_e) / (1.0 - p_e))
}

/// Krippendorff's nominal alpha from the sums per vote count m ≥ 2: the coincidence matrix is
/// o_cc = Σ c(c − 1) / (m − 1) and o_ck = Σ c·k / (m − 1), summed over the counts.
pub fn krippendorff_from_sums(votes: &[&VoteTally]) -> Option<f64> {
    let mut o = [[0.0f64; 3]; 3];
    for v in votes {
        let d = (v.m - 1) as f64;
        if d < 1.0 {
            continue;
        }
        let (s, sq) = ([v.sa, v.sb, v.se], [v.saa, v.sbb, v.see]);
        for c in 0..3 {
            o[c][c] += (sq[c] - s[c]) as f64 / d;
        }
        for (i, j, x) in [(0, 1, v.sab), (0, 2, v.sae), (1, 2, v.sbe)] {
            o[i][j] += x as f64 / d;
            o[j][i] += x as f64 / d;
        }
    }
    alpha_of(&o)
}

fn alpha_of(o: &[[f64; 3]; 3]) -> Option<f64> {
    let n_c: Vec<f64> = (0..3).map(|c| o[c].iter().sum()).collect();
    let n: f64 = n_c.iter().sum();
    if n <= 1.0 {
        return None;
    }
    let off = || (0..3).flat_map(|c| (0..3).map(move |k| (c, k))).filter(|(c, k)| c != k);
    let d_o: f64 = off().map(|(c, k)| o[c][k]).sum();
    let d_e: f64 = off().map(|(c, k)| n_c[c] * n_c[k]).sum::<f64>() / (n - 1.0);
    if d_e.abs() < 1e-12 {
        return None;
    }
    Some(1.0 - d_o / d_e)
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
    alpha_of(&o)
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

    /// The sums per vote count the store keeps, built from items.
    fn tallies(items: &[Vec<usize>]) -> Vec<VoteTally> {
        let mut by: BTreeMap<usize, VoteTally> = BTreeMap::new();
        for it in items {
            let c = |k| it.iter().filter(|&&v| v == k).count() as i64;
            let (a, b, e) = (c(0), c(1), c(2));
            let v =
                by.entry(it.len()).or_insert_with(|| VoteTally { m: it.len() as i64, ..Default::default() });
            v.items += 1;
            v.unanimous += (it.len() >= 2 && [a, b, e].contains(&(it.len() as i64))) as i64;
            (v.sa, v.sb, v.se) = (v.sa + a, v.sb + b, v.se + e);
            (v.saa, v.sbb, v.see) = (v.saa + a * a, v.sbb + b * b, v.see + e * e);
            (v.sab, v.sae, v.sbe) = (v.sab + a * b, v.sae + a * e, v.sbe + b * e);
        }
        by.into_values().collect()
    }

    #[test]
    fn agreement_from_the_tallies_equals_agreement_from_the_items() {
        // Items of 2 to 5 votes drawn from a fixed generator: each item has a better side
        // (A or B) that a vote names 3 times in 5, the other side and "equal" once each.
        let mut x: u64 = 7;
        let mut next = |n: u64| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 33) % n
        };
        let items: Vec<Vec<usize>> = (0..400)
            .map(|_| {
                let m = 2 + next(4) as usize;
                let better = next(2) as usize;
                (0..m).map(|_| [better, better, better, 1 - better, 2][next(5) as usize]).collect()
            })
            .collect();
        let t = tallies(&items);
        for m in 2..=5 {
            let exact: Vec<&Vec<usize>> = items.iter().filter(|i| i.len() == m).collect();
            let v = t.iter().find(|v| v.m == m as i64).unwrap();
            let (a, b) = (fleiss_from_sums(v).unwrap(), fleiss(&exact, m).unwrap());
            assert!((a - b).abs() < 1e-12, "m {m}: {a} against {b}");
        }
        let all: Vec<&Vec<usize>> = items.iter().collect();
        let (a, b) = (
            krippendorff_from_sums(&t.iter().collect::<Vec<_>>()).unwrap(),
            krippendorff_nominal(&all).unwrap(),
        );
        assert!((a - b).abs() < 1e-12, "{a} against {b}");
        // Real agreement on this data: above chance, far from perfect.
        assert!(a > 0.0 && a < 0.5, "{a}");
    }

    #[test]
    fn one_count_of_crowd_labels_with_skips_and_practice_apart() {
        let row = |kind: PairKind, labels: i64, skips: i64| AnnotatorTally {
            annotator_id: 7,
            kind,
            labels,
            skips,
            late: 0,
            decided: labels - skips,
            left_picks: 0,
            first_ms: 0,
            last_ms: 0,
        };
        // Query: 2 answers and a skip; gold: an answer and a skip; a repeat; practice: an
        // answer and a skip.
        let t = DashboardTallies {
            annotators: vec![
                row(PairKind::Query, 3, 1),
                row(PairKind::Gold, 2, 1),
                row(PairKind::Repeat, 1, 0),
                row(PairKind::Practice, 2, 1),
            ],
            ..Default::default()
        };
        let s = project_stats(&t, 1, 3, 0);
        // What a reward version counts (answers on every pair but practice ones): 4.
        assert_eq!((s.answers, s.query_answers, s.skips, s.practice, s.labels), (4, 2, 2, 1, 3));
        // Issue 38: a practice skip is counted, and the annotator's labels are the 4 answers
        // (their skips apart), not the 6 labels and skips.
        assert_eq!(s.practice_skips, 1);
        assert_eq!((s.annotators[0].labels, s.annotators[0].skips), (4, 2));
    }
}

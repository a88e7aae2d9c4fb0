//! Whether more labels are still paying (issue 39): the slope of held-out accuracy per 100
//! labels between the newest reward version and one at least [`MIN_SPAN`] labels before it,
//! with its 95% interval, said in words on the project's Overview.
//!
//! slope = 100 · (a_new − a_old) · 100 / (L_new − L_old) points per 100 labels, and
//! se = √(a_new(1 − a_new)/m_new + a_old(1 − a_old)/m_old) · 100 · 100 / (L_new − L_old),
//! a_· the held-out accuracies (shares), m_· their held-out pairs, L_· their label counts. The
//! two held-out sets overlap (the newer one holds the older: pairs are held out by a hash of
//! the pair), so treating them as independent makes the interval wider, never narrower.

use crate::store::RewardVersionRow;

/// The fewest labels between the two versions compared.
pub const MIN_SPAN: i64 = 50;

/// A slope narrower than this (half-width, points per 100 labels) around zero is "flat".
pub const FLAT_WITHIN: f64 = 2.0;

/// The slope of held-out accuracy against labels, per 100 labels.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelSlope {
    /// The versions compared (older, newer).
    pub versions: (i64, i64),
    /// Labels between them.
    pub labels: i64,
    /// Points of accuracy per 100 labels.
    pub per_100: f64,
    /// Half-width of its 95% interval.
    pub half_width: f64,
}

impl LabelSlope {
    /// The verdict in words.
    pub fn verdict(&self) -> &'static str {
        let (lo, hi) = (self.per_100 - self.half_width, self.per_100 + self.half_width);
        if lo > 0.0 {
            "still paying"
        } else if hi < 0.0 {
            "falling: look at the newest labels"
        } else if self.half_width < FLAT_WITHIN {
            "flat"
        } else {
            "not yet flat (too few held-out pairs to tell)"
        }
    }

    /// The sentence the Overview shows.
    pub fn said(&self) -> String {
        format!(
            "The last {} labels (v{} to v{}) moved held-out accuracy by {:+.1} ± {:.1} points per 100 labels: {}.",
            self.labels,
            self.versions.0,
            self.versions.1,
            self.per_100,
            self.half_width,
            self.verdict()
        )
    }
}

/// The slope between the newest version with a held-out accuracy and the newest one at least
/// [`MIN_SPAN`] labels before it; `None` without two such versions.
pub fn label_slope(versions: &[RewardVersionRow]) -> Option<LabelSlope> {
    let measured: Vec<(&RewardVersionRow, f64)> = versions
        .iter()
        .filter(|v| v.heldout_pairs > 0)
        .filter_map(|v| v.heldout_accuracy.map(|a| (v, a)))
        .collect();
    let &(new, a_new) = measured.iter().max_by_key(|(v, _)| (v.label_count, v.version))?;
    let &(old, a_old) = measured
        .iter()
        .filter(|(v, _)| v.label_count <= new.label_count - MIN_SPAN)
        .max_by_key(|(v, _)| (v.label_count, v.version))?;
    let labels = new.label_count - old.label_count;
    let scale = 100.0 * 100.0 / labels as f64;
    let var = |a: f64, m: i64| a * (1.0 - a) / m as f64;
    let se = (var(a_new, new.heldout_pairs) + var(a_old, old.heldout_pairs)).sqrt() * scale;
    Some(LabelSlope {
        versions: (old.version, new.version),
        labels,
        per_100: (a_new - a_old) * scale,
        half_width: 1.959964 * se,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn version(version: i64, labels: i64, accuracy: f64, pairs: i64) -> RewardVersionRow {
        RewardVersionRow {
            id: version,
            project_id: 1,
            version,
            job_id: 0,
            parent_id: None,
            mode: "scratch".into(),
            path: String::new(),
            label_count: labels,
            pair_count: labels,
            labels_sha256: String::new(),
            aggregation: "mean".into(),
            heldout_accuracy: Some(accuracy),
            heldout_pairs: pairs,
            train_accuracy: 1.0,
            seconds: 1.0,
            created_ms: 0,
        }
    }

    #[test]
    fn the_slope_says_whether_labels_still_pay() {
        // 200 labels from 60% to 80% on 400 held-out pairs: +10 points per 100, well above 0.
        let s = label_slope(&[version(1, 100, 0.6, 400), version(2, 300, 0.8, 400)]).unwrap();
        assert_eq!((s.versions, s.labels), ((1, 2), 200));
        assert!((s.per_100 - 10.0).abs() < 1e-9, "{s:?}");
        let se = ((0.6 * 0.4 / 400.0) + (0.8 * 0.2 / 400.0f64)).sqrt() * 50.0;
        assert!((s.half_width - 1.959964 * se).abs() < 1e-9, "{s:?}");
        assert_eq!(s.verdict(), "still paying");
        assert!(s.said().starts_with("The last 200 labels (v1 to v2) moved held-out accuracy by +10.0 ± "));
        // The same accuracy on many pairs over many labels: flat; on few pairs: cannot tell.
        let flat = label_slope(&[version(1, 1000, 0.8, 4000), version(2, 2000, 0.8, 4000)]).unwrap();
        assert_eq!(flat.verdict(), "flat", "{flat:?}");
        let few = label_slope(&[version(1, 100, 0.8, 10), version(2, 200, 0.8, 10)]).unwrap();
        assert!(few.verdict().starts_with("not yet flat"), "{few:?}");
        // The older version is the newest one at least 50 labels back; closer ones are skipped.
        let s =
            label_slope(&[version(1, 100, 0.5, 100), version(2, 180, 0.7, 100), version(3, 200, 0.7, 100)])
                .unwrap();
        assert_eq!(s.versions, (1, 3));
        // One version, or none with held-out pairs: nothing to say.
        assert!(label_slope(&[version(1, 100, 0.5, 100)]).is_none());
        assert!(label_slope(&[version(1, 100, 0.5, 0), version(2, 300, 0.9, 0)]).is_none());
    }
}

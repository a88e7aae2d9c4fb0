//! Relabeling an offline dataset with the learned reward, and DTR's ensemble normalization:
//! paper Eq. (10) and §"Relabel Offline Data by Ensemble Normalization"; the authors' code
//! `reward_learning/rlhf/utils.py::reward_from_preference` and `D4RL/create_dataset_pref.py`
//! (dtr-spec.md §5, §14.4).
//!
//! Eq. (10), as the authors' code computes it: every member m is z-scored over the whole
//! dataset with the population standard deviation (NumPy's `std`, ddof = 0, no ε), and the
//! z-scores are averaged:
//!   r̂_EN(s, a) = (1/M) Σ_m (r̂_m(s, a) − μ_m) / σ_m.

use super::reward::RewardEnsemble;
use crate::data::{Dataset, Matrix, MetaValue};
use crate::learn::{Error, Result};
use serde::{Deserialize, Serialize};

/// How member rewards become one reward.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Normalization {
    /// Eq. (10): z-score each member, then average (the authors' `--norm_r`).
    #[default]
    Ensemble,
    /// The raw member mean (the authors' default without `--norm_r`: the "w/o EN" ablation).
    None,
    /// Average first, then z-score the mean (the paper's "directly normalize the averaged
    /// reward" comparison, not in the released code).
    MeanThenNormalize,
    /// Min-max scale each member to [0, 1], then average.
    MinMax,
}

impl std::str::FromStr for Normalization {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
            Error::Invalid(format!(
                "unknown normalization {s:?}; one of ensemble, none, mean-then-normalize, min-max"
            ))
        })
    }
}

/// Population mean and standard deviation (ddof = 0), in f64.
fn mean_std(x: &[f32]) -> (f64, f64) {
    let n = x.len() as f64;
    let mean = x.iter().map(|v| f64::from(*v)).sum::<f64>() / n;
    let var = x.iter().map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Combines `[M][N]` member rewards into one reward per row. A member with zero spread
/// contributes zeros under the z-scoring rules (the authors would divide by zero).
pub fn combine(members: &[Vec<f32>], norm: Normalization) -> Vec<f32> {
    combine_with_stats_over(members, norm, None)
}

/// [`combine`], with the normalization statistics (μ, σ, min, max) taken over `rows` only and
/// applied to every row. The authors relabel D4RL's q-learning view, so their statistics leave
/// out timeout rows and the final raw row; [`relabel`] passes those rows.
pub fn combine_with_stats_over(
    members: &[Vec<f32>],
    norm: Normalization,
    rows: Option<&[usize]>,
) -> Vec<f32> {
    let pick = |r: &[f32]| -> Vec<f32> {
        match rows {
            Some(rows) => rows.iter().map(|&i| r[i]).collect(),
            None => r.to_vec(),
        }
    };
    let m = members.len() as f64;
    let n = members.first().map_or(0, Vec::len);
    let scaled: Vec<Vec<f64>> = members
        .iter()
        .map(|r| match norm {
            Normalization::Ensemble => {
                let (mu, sigma) = mean_std(&pick(r));
                r.iter().map(|v| if sigma > 0.0 { (f64::from(*v) - mu) / sigma } else { 0.0 }).collect()
            }
            Normalization::MinMax => {
                let sample = pick(r);
                let lo = sample.iter().copied().fold(f32::INFINITY, f32::min);
                let hi = sample.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let span = f64::from(hi - lo);
                r.iter().map(|v| if span > 0.0 { f64::from(v - lo) / span } else { 0.0 }).collect()
            }
            Normalization::None | Normalization::MeanThenNormalize => {
                r.iter().map(|v| f64::from(*v)).collect()
            }
        })
        .collect();
    let mean: Vec<f64> = (0..n).map(|i| scaled.iter().map(|s| s[i]).sum::<f64>() / m).collect();
    if norm == Normalization::MeanThenNormalize {
        let as32: Vec<f32> = mean.iter().map(|v| *v as f32).collect();
        let (mu, sigma) = mean_std(&pick(&as32));
        return mean.iter().map(|v| if sigma > 0.0 { ((v - mu) / sigma) as f32 } else { 0.0 }).collect();
    }
    mean.into_iter().map(|v| v as f32).collect()
}

/// Pearson correlation of two series (NaN when either is constant).
pub fn pearson(x: &[f32], y: &[f32]) -> f64 {
    let (mx, sx) = mean_std(x);
    let (my, sy) = mean_std(y);
    let n = x.len() as f64;
    let cov = x.iter().zip(y).map(|(a, b)| (f64::from(*a) - mx) * (f64::from(*b) - my)).sum::<f64>() / n;
    cov / (sx * sy)
}

/// What relabeling did.
#[derive(Debug, Clone, Serialize)]
pub struct RelabelReport {
    /// Rows relabeled.
    pub rows: usize,
    /// The normalization used.
    pub normalization: Normalization,
    /// Pearson correlation of the new rewards with the ground truth, when it was known.
    pub pearson_with_ground_truth: Option<f64>,
    /// Seconds spent predicting.
    pub predict_seconds: f64,
}

/// Replaces `ds.rewards` with the learned reward (statistics over the q-learning view's rows,
/// as the authors'). The ground truth, when known, moves to
/// `infos/ground_truth_rewards`; the members' raw rewards go to `infos/reward_members`.
pub fn relabel(ds: &mut Dataset, model: &RewardEnsemble, norm: Normalization) -> Result<RelabelReport> {
    let t0 = std::time::Instant::now();
    let members = model.rewards(ds, 8192)?;
    let predict_seconds = t0.elapsed().as_secs_f64();
    let view = ds.qlearning_view();
    let learned = combine_with_stats_over(&members, norm, Some(view.raw_rows()));
    let n = ds.len();
    let pearson_with_ground_truth = ds.rewards.as_ref().map(|gt| pearson(&learned, gt));
    if let Some(gt) = ds.rewards.take() {
        ds.infos.insert("ground_truth_rewards".into(), Matrix::new(1, gt));
    }
    let m = members.len();
    let mut wide = vec![0f32; n * m];
    for (j, r) in members.iter().enumerate() {
        for (i, v) in r.iter().enumerate() {
            wide[i * m + j] = *v;
        }
    }
    ds.infos.insert("reward_members".into(), Matrix::new(m, wide));
    ds.rewards = Some(learned);
    let norm_name = serde_json::to_value(norm).expect("serializes").as_str().unwrap_or("").to_string();
    ds.metadata.insert("reward_normalization".into(), MetaValue::Text(norm_name));
    ds.metadata.insert("reward_members".into(), MetaValue::Int(m as i64));
    Ok(RelabelReport { rows: n, normalization: norm, pearson_with_ground_truth, predict_seconds })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ensemble_normalization_matches_hand_computed_values() {
        // Member 1: [1, 2, 3] → μ = 2, σ = √(2/3) = 0.816497 → z = [−1.224745, 0, 1.224745].
        // Member 2: [0, 0, 6] → μ = 2, σ = √8 = 2.828427 → z = [−0.707107, −0.707107, 1.414214].
        // Mean: [−0.965926, −0.353553, 1.319479].
        let members = vec![vec![1.0f32, 2.0, 3.0], vec![0.0, 0.0, 6.0]];
        let want = [-0.965_926, -0.353_553, 1.319_479];
        for (g, w) in combine(&members, Normalization::Ensemble).iter().zip(want) {
            assert!((f64::from(*g) - w).abs() < 1e-5, "{g} vs {w}");
        }
        assert_eq!(combine(&members, Normalization::None), vec![0.5, 1.0, 4.5]);
        // Mean [0.5, 1, 4.5] → μ = 2, σ = √(19/6) = 1.779513 → [−0.842927, −0.561951, 1.404879].
        let got = combine(&members, Normalization::MeanThenNormalize);
        for (g, w) in got.iter().zip([-0.842_927, -0.561_951, 1.404_879]) {
            assert!((f64::from(*g) - w).abs() < 1e-5, "{g} vs {w}");
        }
        assert_eq!(combine(&members, Normalization::MinMax), vec![0.0, 0.25, 1.0]);
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.5]) - 0.997_949).abs() < 1e-5);
    }
}

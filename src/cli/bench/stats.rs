//! Statistics of the results table that hold with few seeds, after rliable (Agarwal et al.,
//! "Deep RL at the Edge of the Statistical Precipice", NeurIPS 2021) and its package, which
//! `tests/rliable_crosscheck.rs` checks these numbers against:
//! - per cell, the mean over runs with a 95% percentile bootstrap interval over its runs;
//! - across tasks (datasets), the interquartile mean (IQM: the mean of the middle 50% of all
//!   runs' scores, `scipy.stats.trim_mean(·, 0.25)`) with a stratified bootstrap interval
//!   (runs resampled within each task, `rliable.library.StratifiedBootstrap`);
//! - the probability of improvement P(X > Y): per task the Mann-Whitney U of X's runs over
//!   Y's divided by n_x·n_y (a tie counts ½), averaged over tasks, with an interval from
//!   resampling X's and Y's runs independently within each task
//!   (`StratifiedIndependentBootstrap`);
//! - per comparison, Welch's t-test (two-sided) and Holm's step-down correction over a family.
//!
//! Intervals are arch's `percentile` method: the 2.5th and 97.5th percentiles of the
//! bootstrap replicates (NumPy's linear interpolation), 50 000 replicates as in rliable, the
//! draws from a fixed seed so that a report is reproducible byte for byte.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// Bootstrap replicates of every interval (rliable's default).
pub const REPS: usize = 50_000;

/// A point estimate with its 95% interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    /// The estimate on the data as they are.
    pub point: f64,
    /// 2.5th percentile of the bootstrap replicates.
    pub lo: f64,
    /// 97.5th percentile.
    pub hi: f64,
}

/// NumPy's `percentile(x, q)` with linear interpolation, of already sorted `x`.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let at = q / 100.0 * (sorted.len() - 1) as f64;
    let (i, frac) = (at.floor() as usize, at - at.floor());
    match sorted.get(i + 1) {
        Some(next) => sorted[i] + frac * (next - sorted[i]),
        None => sorted[i],
    }
}

fn interval(point: f64, mut replicates: Vec<f64>) -> Interval {
    replicates.sort_by(f64::total_cmp);
    Interval { point, lo: percentile(&replicates, 2.5), hi: percentile(&replicates, 97.5) }
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// `x` resampled with replacement (as many draws as values).
fn resample(x: &[f64], rng: &mut ChaCha8Rng, out: &mut Vec<f64>) {
    out.clear();
    out.extend((0..x.len()).map(|_| x[rng.random_range(0..x.len())]));
}

/// The mean of one cell's runs with its 95% bootstrap interval (`None` for no runs).
pub fn mean_interval(runs: &[f64], seed: u64) -> Option<Interval> {
    if runs.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut buf = Vec::with_capacity(runs.len());
    let reps = (0..REPS)
        .map(|_| {
            resample(runs, &mut rng, &mut buf);
            mean(&buf)
        })
        .collect();
    Some(interval(mean(runs), reps))
}

/// The interquartile mean of every run of every task (`tasks[t]` holds task t's runs):
/// `scipy.stats.trim_mean(all, 0.25)`, which cuts ⌊n/4⌋ scores from each end.
pub fn iqm(tasks: &[Vec<f64>]) -> f64 {
    let mut all: Vec<f64> = tasks.iter().flatten().copied().collect();
    all.sort_by(f64::total_cmp);
    let cut = all.len() / 4;
    mean(&all[cut..all.len() - cut])
}

/// [`iqm`] with its stratified bootstrap interval (runs resampled within each task).
pub fn iqm_interval(tasks: &[Vec<f64>], seed: u64) -> Option<Interval> {
    if tasks.is_empty() || tasks.iter().any(Vec::is_empty) {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut drawn: Vec<Vec<f64>> = tasks.iter().map(|t| Vec::with_capacity(t.len())).collect();
    let reps = (0..REPS)
        .map(|_| {
            for (t, out) in tasks.iter().zip(drawn.iter_mut()) {
                resample(t, &mut rng, out);
            }
            iqm(&drawn)
        })
        .collect();
    Some(interval(iqm(tasks), reps))
}

/// `stat(X, Y)` with its interval, X's and Y's runs resampled independently within each task
/// (rliable's `StratifiedIndependentBootstrap`, how it compares two methods).
fn paired_interval(
    x: &[Vec<f64>],
    y: &[Vec<f64>],
    seed: u64,
    stat: impl Fn(&[Vec<f64>], &[Vec<f64>]) -> f64,
) -> Option<Interval> {
    if x.is_empty() || y.is_empty() || x.iter().chain(y).any(Vec::is_empty) {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut bx, mut by): (Vec<Vec<f64>>, Vec<Vec<f64>>) = (x.to_vec(), y.to_vec());
    let reps = (0..REPS)
        .map(|_| {
            for (t, out) in x.iter().zip(bx.iter_mut()) {
                resample(t, &mut rng, out);
            }
            for (t, out) in y.iter().zip(by.iter_mut()) {
                resample(t, &mut rng, out);
            }
            stat(&bx, &by)
        })
        .collect();
    Some(interval(stat(x, y), reps))
}

/// IQM(X) − IQM(Y) with its interval ([`paired_interval`]).
pub fn iqm_difference_interval(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> Option<Interval> {
    paired_interval(x, y, seed, |a, b| iqm(a) - iqm(b))
}

/// P(X > Y) of one task: the Mann-Whitney U of `x` over `y` / (n_x n_y), ties ½; exactly ½
/// when the two hold the same runs in the same order (rliable's special case).
fn task_improvement(x: &[f64], y: &[f64]) -> f64 {
    if x == y {
        return 0.5;
    }
    let u: f64 = x
        .iter()
        .map(|a| {
            y.iter()
                .map(|b| match a.partial_cmp(b) {
                    Some(std::cmp::Ordering::Greater) => 1.0,
                    Some(std::cmp::Ordering::Equal) => 0.5,
                    _ => 0.0,
                })
                .sum::<f64>()
        })
        .sum();
    u / (x.len() * y.len()) as f64
}

/// The probability of improvement of X over Y averaged over tasks (`x[t]`, `y[t]`: task t's
/// runs of each).
pub fn probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    mean(&x.iter().zip(y).map(|(a, b)| task_improvement(a, b)).collect::<Vec<_>>())
}

/// [`probability_of_improvement`] with its interval ([`paired_interval`]; the two over the
/// same tasks).
pub fn probability_of_improvement_interval(x: &[Vec<f64>], y: &[Vec<f64>], seed: u64) -> Option<Interval> {
    if x.len() != y.len() {
        return None;
    }
    paired_interval(x, y, seed, probability_of_improvement)
}

/// Welch's unequal-variances t-test of mean(a) − mean(b).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Welch {
    /// The t statistic.
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p: f64,
}

/// Welch's test; `None` with fewer than two runs on a side or no spread on both.
pub fn welch(a: &[f64], b: &[f64]) -> Option<Welch> {
    let var = |x: &[f64]| {
        let m = mean(x);
        x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64
    };
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let (va, vb) = (var(a) / a.len() as f64, var(b) / b.len() as f64);
    if va + vb <= 0.0 {
        return None;
    }
    let t = (mean(a) - mean(b)) / (va + vb).sqrt();
    let df = (va + vb).powi(2) / (va * va / (a.len() - 1) as f64 + vb * vb / (b.len() - 1) as f64);
    // P(|T| > |t|) = I_{df/(df+t²)}(df/2, 1/2).
    let p = regularized_beta(df / (df + t * t), df / 2.0, 0.5);
    Some(Welch { t, df, p })
}

/// Holm's step-down correction: which of the family's p-values are rejected at level
/// `alpha` (sorted ascending, the i-th smallest against α/(m − i), stopping at the first that
/// is not).
pub fn holm(p: &[f64], alpha: f64) -> Vec<bool> {
    let mut order: Vec<usize> = (0..p.len()).collect();
    order.sort_by(|&i, &j| p[i].total_cmp(&p[j]));
    let mut rejected = vec![false; p.len()];
    for (rank, &i) in order.iter().enumerate() {
        if p[i] <= alpha / (p.len() - rank) as f64 {
            rejected[i] = true;
        } else {
            break;
        }
    }
    rejected
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms: ~15 digits).
fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularized incomplete beta I_x(a, b), by its continued fraction (Lentz).
fn regularized_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    // The fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry otherwise.
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - regularized_beta(1.0 - x, b, a);
    }
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    if d.abs() < tiny {
        d = tiny;
    }
    d = 1.0 / d;
    let mut f = d;
    for m in 1..=300 {
        let m = m as f64;
        for num in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + num * d;
            if d.abs() < tiny {
                d = tiny;
            }
            c = 1.0 + num / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            f *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * f / a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tests_and_the_trimmed_mean_match_known_values() {
        // scipy 1.17 stats.ttest_ind([1,2,3,4], [2,4,6,8,10], equal_var=False).
        let w = welch(&[1.0, 2.0, 3.0, 4.0], &[2.0, 4.0, 6.0, 8.0, 10.0]).unwrap();
        assert!((w.t + 2.251_436_323_159_369_5).abs() < 1e-12, "{w:?}");
        assert!((w.df - 5.520_787_746_170_677).abs() < 1e-9, "{w:?}");
        assert!((w.p - 0.069_133_593_192_392_37).abs() < 1e-10, "{w:?}");
        // t with df = 1 is Cauchy: P(|T| > 1) = 1/2.
        assert!((regularized_beta(0.5, 0.5, 0.5) - 0.5).abs() < 1e-12);
        // trim_mean of 0..=9 cuts 2 from each end: mean of 2..=7.
        let t: Vec<f64> = (0..10).map(f64::from).collect();
        assert_eq!(iqm(&[t[..5].to_vec(), t[5..].to_vec()]), 4.5);
        // Holm at 0.05 over (0.01, 0.04, 0.03): 0.01 ≤ 0.05/3, then 0.03 > 0.05/2 stops.
        assert_eq!(holm(&[0.01, 0.04, 0.03], 0.05), vec![true, false, false]);
        assert_eq!(holm(&[0.001, 0.02, 0.04], 0.05), vec![true, true, true]);
        // Mann-Whitney with a tie: x = (1, 3), y = (1, 2): pairs 1>1 ½, 1>2 0, 3>1 1, 3>2 1.
        assert_eq!(probability_of_improvement(&[vec![1.0, 3.0]], &[vec![1.0, 2.0]]), 2.5 / 4.0);
        assert_eq!(probability_of_improvement(&[vec![1.0, 2.0]], &[vec![1.0, 2.0]]), 0.5);
    }

    #[test]
    fn intervals_cover_the_point_and_narrow_with_runs() {
        let few: Vec<f64> = vec![10.0, 14.0, 9.0];
        let many: Vec<f64> = (0..30).map(|i| [10.0, 14.0, 9.0][i % 3]).collect();
        let (a, b) = (mean_interval(&few, 0).unwrap(), mean_interval(&many, 0).unwrap());
        assert!(a.lo <= a.point && a.point <= a.hi && b.lo <= b.point && b.point <= b.hi);
        assert!(b.hi - b.lo < (a.hi - a.lo) / 2.0, "{a:?} {b:?}");
        assert_eq!(mean_interval(&few, 0), mean_interval(&few, 0), "one seed, one interval");
        let x = vec![vec![5.0, 6.0, 7.0], vec![1.0, 2.0, 3.0]];
        let y = vec![vec![0.0, 1.0, 2.0], vec![0.0, 1.0, 1.5]];
        let p = probability_of_improvement_interval(&x, &y, 0).unwrap();
        assert!(p.point > 0.8 && p.lo <= p.point && p.hi <= 1.0, "{p:?}");
    }
}

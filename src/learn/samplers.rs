//! Query samplers: which pairs of segments to ask about next.
//! - `uniform`: two windows drawn uniformly among all valid windows (inside one episode, no
//!   timeout row), Uni-RLHF's rule (`offline_d4rl.py::sample`) without its quirk of never
//!   using the last episode.
//! - `disagreement`: from a pool of uniform pairs, those where the reward ensemble's members
//!   disagree most: the variance over members of P_ψ(b ≻ a) (PEBBLE's ensemble sampling).
//! - `entropy`: those where the ensemble-mean P_ψ(b ≻ a) is closest to 0.5 (binary entropy).
//! - `kcenter`: a diverse subset of the pool, greedy k-center on standardized segment features
//!   (mean observation and action of both segments).
//!
//! With `comparable`, the second segment of each pair is the pool window whose start state is
//! nearest the first's (standardized observations), so pairs compare like with like.

use crate::data::Dataset;
use crate::data::labels::Segment;
use crate::learn::{Error, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Anything that gives each ensemble member's P(b ≻ a) for pairs; the reward ensemble does.
pub trait PreferenceModel {
    /// `out[i][m]`: member `m`'s probability that `pairs[i].1` is preferred to `pairs[i].0`,
    /// or why the model cannot score this dataset.
    fn member_probs(&self, ds: &Dataset, pairs: &[(Segment, Segment)]) -> Result<Vec<Vec<f64>>>;
}

/// Which sampler.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// Uniform windows.
    #[default]
    Uniform,
    /// Ensemble disagreement (needs a model).
    Disagreement,
    /// Ensemble entropy (needs a model).
    Entropy,
    /// k-center diversity.
    Kcenter,
}

impl std::str::FromStr for SamplerKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
            Error::Invalid(format!("unknown sampler {s:?}; one of uniform, disagreement, entropy, kcenter"))
        })
    }
}

/// Sampler settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    /// Which sampler.
    pub kind: SamplerKind,
    /// Segment length.
    pub len: usize,
    /// Pool size as a multiple of the pairs wanted (PEBBLE uses 10).
    pub pool_factor: usize,
    /// Pair only segments with nearby start states.
    pub comparable: bool,
}

impl SamplerConfig {
    /// Uniform pairs of `len`-row segments.
    pub fn uniform(len: usize) -> Self {
        SamplerConfig { kind: SamplerKind::Uniform, len, pool_factor: 10, comparable: false }
    }
}

/// All valid windows of one length, for uniform draws.
pub struct Windows {
    /// (first valid start, number of starts) per episode with room for a window.
    runs: Vec<(usize, usize)>,
    /// Cumulative window counts, for a binary search.
    cumulative: Vec<usize>,
    len: usize,
}

impl Windows {
    /// The windows of `len` rows of `ds`; `None` if there are none.
    pub fn new(ds: &Dataset, len: usize) -> Option<Windows> {
        let mut runs = Vec::new();
        let mut cumulative = Vec::new();
        let mut total = 0;
        let n = ds.len();
        for e in ds.episodes() {
            // A timeout row (even one flagged terminal too) and the final raw row are not in
            // D4RL's q-learning view: the usable part ends one row early.
            let last = e.end() - 1;
            let usable = e.len - usize::from(ds.timeouts[last] || last == n - 1);
            if len >= 1 && usable >= len {
                let n = usable - len + 1;
                runs.push((e.start, n));
                total += n;
                cumulative.push(total);
            }
        }
        (total > 0).then_some(Windows { runs, cumulative, len })
    }

    /// The windows of `len` rows that cover one of `rows` (the row in the window's middle
    /// where the episode allows), each once; `None` if none fits.
    pub fn covering(ds: &Dataset, len: usize, rows: &[usize]) -> Option<Windows> {
        let all = Windows::new(ds, len)?;
        let mut starts = std::collections::BTreeSet::new();
        for &r in rows {
            // The episode run (first start, starts) whose windows can hold row r.
            let Some(&(first, n)) = all.runs.iter().find(|(first, n)| r >= *first && r < first + n - 1 + len)
            else {
                continue;
            };
            starts.insert(r.saturating_sub(len / 2).clamp(first, first + n - 1));
        }
        let runs: Vec<(usize, usize)> = starts.into_iter().map(|s| (s, 1)).collect();
        let cumulative = (1..=runs.len()).collect();
        (!runs.is_empty()).then_some(Windows { runs, cumulative, len })
    }

    /// Number of windows.
    pub fn count(&self) -> usize {
        self.cumulative.last().copied().unwrap_or(0)
    }

    /// A uniformly drawn window.
    pub fn draw(&self, rng: &mut impl Rng) -> Segment {
        let k = rng.random_range(0..self.count());
        let e = self.cumulative.partition_point(|&c| c <= k);
        let before = if e == 0 { 0 } else { self.cumulative[e - 1] };
        Segment { start: self.runs[e].0 + (k - before), len: self.len }
    }
}

/// Per-column mean and std of the observations, for standardized distances.
fn obs_scale(ds: &Dataset) -> (Vec<f64>, Vec<f64>) {
    let d = ds.obs_dim();
    let n = ds.len() as f64;
    let mut mean = vec![0.0; d];
    let mut sq = vec![0.0; d];
    for row in ds.observations.data.chunks_exact(d) {
        for j in 0..d {
            mean[j] += f64::from(row[j]);
            sq[j] += f64::from(row[j]).powi(2);
        }
    }
    let std = (0..d)
        .map(|j| {
            mean[j] /= n;
            (sq[j] / n - mean[j] * mean[j]).max(0.0).sqrt().max(1e-6)
        })
        .collect();
    (mean, std)
}

fn dist2(ds: &Dataset, scale: &(Vec<f64>, Vec<f64>), r1: usize, r2: usize) -> f64 {
    let (x, y) = (ds.observations.row(r1), ds.observations.row(r2));
    (0..x.len()).map(|j| ((f64::from(x[j]) - f64::from(y[j])) / scale.1[j]).powi(2)).sum()
}

/// Mean observation and action of a segment, standardized.
fn features(ds: &Dataset, seg: Segment, scale: &(Vec<f64>, Vec<f64>), out: &mut Vec<f64>) {
    let d = ds.obs_dim();
    let a = ds.act_dim();
    let n = seg.len as f64;
    let mut f = vec![0.0; d + a];
    for r in seg.start..seg.end() {
        for (j, v) in ds.observations.row(r).iter().enumerate() {
            f[j] += (f64::from(*v) - scale.0[j]) / scale.1[j] / n;
        }
        for (j, v) in ds.actions.row(r).iter().enumerate() {
            f[d + j] += f64::from(*v) / n;
        }
    }
    out.extend(f);
}

/// `n` pairs of uniform windows (`comparable`: the second is the nearest start state among
/// `pool_factor` draws).
fn uniform_pairs(
    ds: &Dataset,
    w: &Windows,
    n: usize,
    cfg: &SamplerConfig,
    rng: &mut impl Rng,
) -> Vec<(Segment, Segment)> {
    let scale = cfg.comparable.then(|| obs_scale(ds));
    (0..n)
        .map(|_| {
            let a = w.draw(rng);
            let b = match &scale {
                None => loop {
                    let b = w.draw(rng);
                    if b != a || w.count() == 1 {
                        break b;
                    }
                },
                Some(scale) => (0..cfg.pool_factor.max(1))
                    .map(|_| w.draw(rng))
                    .filter(|b| *b != a)
                    .min_by(|x, y| {
                        dist2(ds, scale, a.start, x.start).total_cmp(&dist2(ds, scale, a.start, y.start))
                    })
                    .unwrap_or_else(|| w.draw(rng)),
            };
            (a, b)
        })
        .collect()
}

/// Draws `n` query pairs. Model-based samplers need `model`.
pub fn sample_pairs(
    ds: &Dataset,
    n: usize,
    cfg: &SamplerConfig,
    model: Option<&dyn PreferenceModel>,
    rng: &mut impl Rng,
) -> Result<Vec<(Segment, Segment)>> {
    let w = Windows::new(ds, cfg.len).ok_or_else(|| {
        Error::Invalid(format!("no episode has room for a {}-row segment (without its timeout row)", cfg.len))
    })?;
    sample_pairs_within(ds, &w, n, cfg, model, rng)
}

/// [`sample_pairs`] with both segments of every pair drawn from `w` (e.g. the windows through
/// one region of the state space: [`Windows::covering`]).
pub fn sample_pairs_within(
    ds: &Dataset,
    w: &Windows,
    n: usize,
    cfg: &SamplerConfig,
    model: Option<&dyn PreferenceModel>,
    rng: &mut impl Rng,
) -> Result<Vec<(Segment, Segment)>> {
    if cfg.kind == SamplerKind::Uniform {
        return Ok(uniform_pairs(ds, w, n, cfg, rng));
    }
    if n == 0 {
        return Ok(Vec::new());
    }
    let pool = uniform_pairs(ds, w, n * cfg.pool_factor.max(1), cfg, rng);
    let pick_top = |scores: Vec<f64>| -> Vec<(Segment, Segment)> {
        let mut order: Vec<usize> = (0..pool.len()).collect();
        order.sort_by(|&i, &j| scores[j].total_cmp(&scores[i]));
        order.into_iter().take(n).map(|i| pool[i]).collect()
    };
    match cfg.kind {
        SamplerKind::Uniform => unreachable!("handled above"),
        SamplerKind::Disagreement | SamplerKind::Entropy => {
            let model = model
                .ok_or_else(|| Error::Invalid(format!("the {:?} sampler needs a reward model", cfg.kind)))?;
            let probs = model.member_probs(ds, &pool)?;
            let scores = probs
                .iter()
                .map(|p| {
                    let m = p.iter().sum::<f64>() / p.len() as f64;
                    if cfg.kind == SamplerKind::Disagreement {
                        p.iter().map(|x| (x - m).powi(2)).sum::<f64>() / p.len() as f64
                    } else {
                        let m = m.clamp(1e-12, 1.0 - 1e-12);
                        -(m * m.ln() + (1.0 - m) * (1.0 - m).ln())
                    }
                })
                .collect();
            Ok(pick_top(scores))
        }
        SamplerKind::Kcenter => {
            let scale = obs_scale(ds);
            let mut feats = Vec::new();
            for (a, b) in &pool {
                features(ds, *a, &scale, &mut feats);
                features(ds, *b, &scale, &mut feats);
            }
            let dim = feats.len() / pool.len();
            let row = |i: usize| &feats[i * dim..(i + 1) * dim];
            let d2 =
                |i: usize, j: usize| row(i).iter().zip(row(j)).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            let first = rng.random_range(0..pool.len());
            let mut chosen = vec![first];
            let mut nearest: Vec<f64> = (0..pool.len()).map(|i| d2(i, first)).collect();
            while chosen.len() < n.min(pool.len()) {
                let far = (0..pool.len())
                    .max_by(|&i, &j| nearest[i].total_cmp(&nearest[j]))
                    .expect("pool is not empty");
                chosen.push(far);
                for (i, d) in nearest.iter_mut().enumerate() {
                    *d = d.min(d2(i, far));
                }
            }
            Ok(chosen.into_iter().map(|i| pool[i]).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Matrix;
    use crate::data::labels::EpisodeIndex;
    use rand::SeedableRng;

    #[test]
    fn windows_avoid_timeout_rows_even_when_also_terminal_and_the_final_row() {
        // Episodes: rows 0..5 end in a row flagged terminal *and* timeout; rows 5..10 run to
        // the end of the data.
        let n = 10;
        let mut ds = Dataset::from_rows(
            Matrix::new(1, (0..n).map(|i| i as f32).collect()),
            Matrix::new(1, vec![0.0; n]),
        );
        ds.terminals[4] = true;
        ds.timeouts[4] = true;
        let w = Windows::new(&ds, 4).unwrap();
        // Usable rows: 0..4 (one window) and 5..9 (one window).
        assert_eq!(w.count(), 2);
        let idx = EpisodeIndex::new(&ds);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        for _ in 0..50 {
            let s = w.draw(&mut rng);
            assert!(s == Segment { start: 0, len: 4 } || s == Segment { start: 5, len: 4 }, "{s:?}");
            idx.check(s).unwrap();
        }
        assert!(idx.check(Segment { start: 6, len: 4 }).is_err(), "the final row is refused");
        assert!(idx.check(Segment { start: 1, len: 4 }).is_err(), "the timeout row is refused");
        // Windows through rows 2 and 7: the one window of each episode.
        let through = Windows::covering(&ds, 4, &[2, 7, 9]).unwrap();
        assert_eq!(through.count(), 2);
        let mut seen: Vec<Segment> = (0..40).map(|_| through.draw(&mut rng)).collect();
        seen.sort_by_key(|s| s.start);
        seen.dedup();
        assert_eq!(seen, [Segment { start: 0, len: 4 }, Segment { start: 5, len: 4 }]);
        assert!(Windows::covering(&ds, 4, &[]).is_none());
    }
}

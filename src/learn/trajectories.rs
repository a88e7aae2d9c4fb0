//! The sequence data that return-conditioned policies train on: the relabeled q-learning view
//! cut into paths, state statistics, returns-to-go, and DTR's training batch (dtr-spec.md §§6-7,
//! the authors' `create_dataset_pref.py` and `experiment.py::get_batch`).
//!
//! Two segmentations (§6, §14.9): `chunks` reproduces the released code, which never sees the
//! episode flags and cuts the view into consecutive fixed-length chunks (1000 rows for D4RL
//! MuJoCo), dropping the tail, so timesteps are chunk positions and returns-to-go run across
//! episode boundaries; `episodes` splits on the real terminals and timeouts, as QT does.

use crate::data::Dataset;
use crate::learn::{Error, Result};
use rand::Rng;
use rand::distr::{Distribution, weighted::WeightedIndex};
use serde::{Deserialize, Serialize};

/// How the view is cut into paths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Segmentation {
    /// Consecutive chunks of `chunk_len` rows (the authors' code; 1000 for D4RL).
    Chunks,
    /// One path per episode.
    Episodes,
}

/// The affine map between an environment's action box and the policy's (−1, 1) (its tanh
/// head): u = 2(a − low)/(high − low) − 1. The authors' MuJoCo boxes are [−1, 1], where it is
/// the identity; Pendulum's torque is [−2, 2].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionScale {
    /// Lower bounds.
    pub low: Vec<f32>,
    /// Upper bounds.
    pub high: Vec<f32>,
}

impl ActionScale {
    /// From an action space's bounds; `None` when they are already [−1, 1] or not finite.
    pub fn from_bounds(low: &[f64], high: &[f64]) -> Option<ActionScale> {
        let unit = low.iter().all(|l| *l == -1.0) && high.iter().all(|h| *h == 1.0);
        let finite =
            low.iter().chain(high).all(|x| x.is_finite()) && low.iter().zip(high).all(|(l, h)| h > l);
        (!unit && finite).then(|| ActionScale {
            low: low.iter().map(|x| *x as f32).collect(),
            high: high.iter().map(|x| *x as f32).collect(),
        })
    }

    /// Environment action → policy units.
    pub fn to_unit(&self, a: &mut [f32]) {
        for (d, v) in a.iter_mut().enumerate() {
            *v = 2.0 * (*v - self.low[d]) / (self.high[d] - self.low[d]) - 1.0;
        }
    }

    /// Policy units → environment action.
    pub fn from_unit(&self, u: &mut [f32]) {
        for (d, v) in u.iter_mut().enumerate() {
            *v = self.low[d] + (*v + 1.0) * 0.5 * (self.high[d] - self.low[d]);
        }
    }
}

/// One path: rows `[start, start + len)` of the arrays in [`Trajectories`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Path {
    /// First row.
    pub start: usize,
    /// Rows.
    pub len: usize,
}

/// The paths and their per-row arrays, in q-learning view order.
#[derive(Debug, Clone)]
pub struct Trajectories {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Raw observations, `rows × obs_dim`.
    pub observations: Vec<f32>,
    /// Actions in policy units (scaled, then clipped as configured), `rows × act_dim`.
    pub actions: Vec<f32>,
    /// The (learned) reward of each row.
    pub rewards: Vec<f32>,
    /// Terminal flag of each row.
    pub terminals: Vec<bool>,
    /// Σ of rewards from each row to the end of its path (undiscounted).
    pub returns_to_go: Vec<f32>,
    /// Position of each row within its path.
    pub timesteps: Vec<usize>,
    /// The paths.
    pub paths: Vec<Path>,
    /// Per-dimension mean of the path observations.
    pub state_mean: Vec<f32>,
    /// Per-dimension population std of the path observations, + 1e-6.
    pub state_std: Vec<f32>,
    /// The map from the environment's action box, when it is not [−1, 1].
    pub action_scale: Option<ActionScale>,
}

impl Trajectories {
    /// Cuts `ds`'s q-learning view into paths. `ds.rewards` must hold the reward to train on
    /// (after relabeling, the learned one).
    pub fn build(
        ds: &Dataset,
        seg: Segmentation,
        chunk_len: usize,
        action_clip: f32,
        action_scale: Option<ActionScale>,
    ) -> Result<Trajectories> {
        let rewards = ds
            .rewards
            .as_ref()
            .ok_or_else(|| Error::invalid("the dataset has no rewards: relabel it first"))?;
        let view = ds.qlearning_view();
        let rows = view.raw_rows();
        if rows.is_empty() {
            return Err(Error::invalid("the dataset has no transitions"));
        }
        let (o, a) = (ds.obs_dim(), ds.act_dim());
        let mut t = Trajectories {
            obs_dim: o,
            act_dim: a,
            observations: Vec::with_capacity(rows.len() * o),
            actions: Vec::with_capacity(rows.len() * a),
            rewards: Vec::with_capacity(rows.len()),
            terminals: Vec::with_capacity(rows.len()),
            returns_to_go: vec![0.0; rows.len()],
            timesteps: vec![0; rows.len()],
            paths: Vec::new(),
            state_mean: vec![0.0; o],
            state_std: vec![0.0; o],
            action_scale,
        };
        if let Some(sc) = &t.action_scale
            && (sc.low.len() != a || sc.high.len() != a)
        {
            return Err(Error::Invalid(format!(
                "the action bounds have {} dimensions, the dataset's actions {a}",
                sc.low.len()
            )));
        }
        for &r in rows {
            t.observations.extend_from_slice(ds.observations.row(r));
            let mut act = ds.actions.row(r).to_vec();
            if let Some(sc) = &t.action_scale {
                sc.to_unit(&mut act);
            }
            t.actions.extend(act.iter().map(|x| x.clamp(-action_clip, action_clip)));
            t.rewards.push(rewards[r]);
            t.terminals.push(ds.terminals[r]);
        }
        match seg {
            Segmentation::Chunks => {
                if chunk_len == 0 {
                    return Err(Error::invalid("chunk_len must be at least 1"));
                }
                for c in 0..rows.len() / chunk_len {
                    t.paths.push(Path { start: c * chunk_len, len: chunk_len });
                }
                if t.paths.is_empty() {
                    return Err(Error::Invalid(format!(
                        "{} q-learning rows make no full chunk of {chunk_len}: use the episodes segmentation",
                        rows.len()
                    )));
                }
            }
            Segmentation::Episodes => {
                // View rows are in raw order; a path ends where the next view row is not the
                // next raw row of the same episode.
                let mut start = 0;
                for i in 0..rows.len() {
                    let last = i + 1 == rows.len()
                        || rows[i + 1] != rows[i] + 1
                        || ds.terminals[rows[i]]
                        || ds.timeouts[rows[i]];
                    if last {
                        t.paths.push(Path { start, len: i + 1 - start });
                        start = i + 1;
                    }
                }
            }
        }
        for p in &t.paths {
            let mut acc = 0f64;
            for i in (p.start..p.start + p.len).rev() {
                acc += f64::from(t.rewards[i]);
                t.returns_to_go[i] = acc as f32;
                t.timesteps[i] = i - p.start;
            }
        }
        // State statistics over the rows that belong to paths (chunking drops the tail).
        let used: usize = t.paths.iter().map(|p| p.len).sum();
        let mut mean = vec![0f64; o];
        let mut sq = vec![0f64; o];
        for p in &t.paths {
            for row in t.observations[p.start * o..(p.start + p.len) * o].chunks_exact(o) {
                for d in 0..o {
                    mean[d] += f64::from(row[d]);
                }
            }
        }
        mean.iter_mut().for_each(|m| *m /= used as f64);
        for p in &t.paths {
            for row in t.observations[p.start * o..(p.start + p.len) * o].chunks_exact(o) {
                for d in 0..o {
                    sq[d] += (f64::from(row[d]) - mean[d]).powi(2);
                }
            }
        }
        for d in 0..o {
            t.state_mean[d] = mean[d] as f32;
            t.state_std[d] = ((sq[d] / used as f64).sqrt() + 1e-6) as f32;
        }
        Ok(t)
    }

    /// The return of each path (Σ of its rewards).
    pub fn path_returns(&self) -> Vec<f64> {
        self.paths.iter().map(|p| f64::from(self.returns_to_go[p.start])).collect()
    }

    /// The largest path return: the scale of the inference targets.
    pub fn max_return(&self) -> f64 {
        self.path_returns().into_iter().fold(f64::NEG_INFINITY, f64::max)
    }

    /// The longest path.
    pub fn max_len(&self) -> usize {
        self.paths.iter().map(|p| p.len).max().unwrap_or(0)
    }

    /// Rows that belong to paths.
    pub fn rows_used(&self) -> usize {
        self.paths.iter().map(|p| p.len).sum()
    }

    /// Normalizes one observation in place.
    pub fn normalize(&self, obs: &mut [f32]) {
        for (d, v) in obs.iter_mut().enumerate() {
            *v = (*v - self.state_mean[d]) / self.state_std[d];
        }
    }

    /// DTR's training batch (§7): `batch` windows of `k` steps, paths drawn with probability
    /// ∝ length, start uniform in the path, left-padded.
    pub fn sample<R: Rng>(
        &self,
        rng: &mut R,
        batch: usize,
        k: usize,
        rtg_scale: f32,
        max_ep_len: usize,
    ) -> Batch {
        let starts = self.draw_starts(rng, batch);
        self.batch_at(&starts, k, rtg_scale, max_ep_len)
    }

    /// The random part of [`Trajectories::sample`]: `batch` (path, offset) pairs, the path
    /// with probability ∝ its length (`p_sample`), the offset uniform in `[0, len)`.
    pub fn draw_starts<R: Rng>(&self, rng: &mut R, batch: usize) -> Vec<(usize, usize)> {
        let weights = WeightedIndex::new(self.paths.iter().map(|p| p.len)).expect("paths are non-empty");
        (0..batch)
            .map(|_| {
                let p = weights.sample(rng);
                (p, rng.random_range(0..self.paths[p].len))
            })
            .collect()
    }

    /// The batch of windows starting at (path, offset) pairs.
    pub fn batch_at(&self, starts: &[(usize, usize)], k: usize, rtg_scale: f32, max_ep_len: usize) -> Batch {
        let (o, a, b) = (self.obs_dim, self.act_dim, starts.len());
        let mut out = Batch {
            batch: b,
            k,
            obs_dim: o,
            act_dim: a,
            states: vec![0.0; b * k * o],
            actions: vec![0.0; b * k * a],
            rewards: vec![0.0; b * k],
            dones: vec![1.0; b * k],
            returns_to_go: vec![0.0; b * (k + 1)],
            timesteps: vec![0; b * k],
            mask: vec![0.0; b * k],
        };
        for (bi, &(p, si)) in starts.iter().enumerate() {
            let path = self.paths[p];
            let tlen = k.min(path.len - si);
            let pad = k - tlen;
            for j in 0..k {
                let dst = bi * k + j;
                if j < pad {
                    // Zero states before normalization, as the authors pad (→ −μ/σ).
                    for d in 0..o {
                        out.states[dst * o + d] = -self.state_mean[d] / self.state_std[d];
                    }
                    continue;
                }
                let row = path.start + si + (j - pad);
                for d in 0..o {
                    out.states[dst * o + d] =
                        (self.observations[row * o + d] - self.state_mean[d]) / self.state_std[d];
                }
                out.actions[dst * a..(dst + 1) * a].copy_from_slice(&self.actions[row * a..(row + 1) * a]);
                out.rewards[dst] = self.rewards[row];
                out.dones[dst] = if self.terminals[row] { 1.0 } else { 0.0 };
                out.timesteps[dst] = self.timesteps[row].min(max_ep_len - 1) as i64;
                out.mask[dst] = 1.0;
            }
            // tlen + 1 return-to-go values; the one past the path end is 0.
            let late = usize::from(crate::learn::mutations::active(
                crate::learn::mutations::Mutation::ShiftedReturnsToGo,
            ));
            for j in 0..=tlen {
                let at = si + j + late;
                let v = if at < path.len { self.returns_to_go[path.start + at] } else { 0.0 };
                out.returns_to_go[bi * (k + 1) + pad + j] = v / rtg_scale;
            }
        }
        out
    }
}

/// One training batch on the host (row-major, `B × K × ·`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Batch {
    /// B.
    pub batch: usize,
    /// K.
    pub k: usize,
    /// O.
    pub obs_dim: usize,
    /// A.
    pub act_dim: usize,
    /// Normalized states `[B, K, O]`.
    pub states: Vec<f32>,
    /// Dataset actions `[B, K, A]` (also the BC targets).
    pub actions: Vec<f32>,
    /// Rewards `[B, K]`.
    pub rewards: Vec<f32>,
    /// Terminal flags `[B, K]` (1 on padding).
    pub dones: Vec<f32>,
    /// Scaled returns-to-go `[B, K + 1]`; the model reads the first K.
    pub returns_to_go: Vec<f32>,
    /// Timesteps `[B, K]`.
    pub timesteps: Vec<i64>,
    /// 1 on real steps, 0 on padding, `[B, K]`.
    pub mask: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Matrix;

    fn toy() -> Dataset {
        // Two episodes of 5 and 4 rows; obs = row index, reward = 1.
        let n = 9;
        let mut ds = Dataset::from_rows(
            Matrix::new(1, (0..n).map(|i| i as f32).collect()),
            Matrix::new(1, vec![2.0; n]),
        );
        ds.rewards = Some(vec![1.0; n]);
        ds.terminals[4] = true;
        ds.timeouts[8] = true;
        ds
    }

    #[test]
    fn episodes_and_chunks() {
        let ds = toy();
        let t = Trajectories::build(&ds, Segmentation::Episodes, 0, 0.999, None).unwrap();
        // The timeout row leaves the view, so the second episode keeps 3 rows.
        assert_eq!(t.paths, vec![Path { start: 0, len: 5 }, Path { start: 5, len: 3 }]);
        assert_eq!(t.returns_to_go[..5], [5.0, 4.0, 3.0, 2.0, 1.0]);
        assert_eq!(t.timesteps[5..], [0, 1, 2]);
        assert!(t.actions.iter().all(|a| *a == 0.999));
        let c = Trajectories::build(&ds, Segmentation::Chunks, 3, 1.0, None).unwrap();
        assert_eq!(c.paths.len(), 2);
        assert_eq!(c.returns_to_go[..3], [3.0, 2.0, 1.0]);
    }

    #[test]
    fn batch_pads_on_the_left() {
        let ds = toy();
        let t = Trajectories::build(&ds, Segmentation::Episodes, 0, 1.0, None).unwrap();
        // Path 0 from offset 3: two real steps, left-padded to K = 4.
        let b = t.batch_at(&[(0, 3)], 4, 10.0, 1000);
        assert_eq!(b.mask, [0.0, 0.0, 1.0, 1.0]);
        assert_eq!(b.dones, [1.0, 1.0, 0.0, 1.0]);
        assert_eq!(b.timesteps, [0, 0, 3, 4]);
        assert_eq!(b.returns_to_go, [0.0, 0.0, 0.2, 0.1, 0.0]);
        let pad = -t.state_mean[0] / t.state_std[0];
        assert!((b.states[0] - pad).abs() < 1e-6);
        assert!((b.states[2] - (3.0 - t.state_mean[0]) / t.state_std[0]).abs() < 1e-6);
    }
}

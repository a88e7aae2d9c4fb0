//! The in-memory dataset: raw rows in D4RL order, split into episodes by `terminals | timeouts`,
//! and the q-learning view that D4RL's `qlearning_dataset` builds and Uni-RLHF labels index.

use super::{Error, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Metadata key set by loaders when the file had no `timeouts` array.
pub const NO_TIMEOUTS: &str = "preflab_no_timeouts";

/// A row-major `[rows, cols]` array of f32.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Matrix {
    /// Number of columns.
    pub cols: usize,
    /// `rows × cols` values, row after row.
    pub data: Vec<f32>,
}

impl Matrix {
    /// Wraps `data` as rows of `cols` values.
    pub fn new(cols: usize, data: Vec<f32>) -> Self {
        debug_assert!(cols > 0 && data.len().is_multiple_of(cols));
        Matrix { cols, data }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.data.len().checked_div(self.cols).unwrap_or(0)
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.cols..(i + 1) * self.cols]
    }
}

/// A scalar from a file's `metadata/*` group (or Minari's `metadata.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum MetaValue {
    /// A string.
    Text(String),
    /// An integer.
    Int(i64),
    /// A float.
    Float(f64),
}

/// Where a dataset came from, so it can be written back the same way.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "format", rename_all = "snake_case")]
pub enum SourceFormat {
    /// A D4RL-layout HDF5 file; `float64` for the medium-replay variant.
    D4rl {
        /// Whether the float arrays were float64.
        float64: bool,
    },
    /// A Minari dataset.
    Minari {
        /// Minari's `dataset_id`.
        dataset_id: Option<String>,
    },
    /// Built in memory (generated).
    Memory,
}

/// Raw rows of an offline dataset, D4RL style: row `i` is `(obs[i], act[i], r[i])`, and an
/// episode ends at row `i` when `terminals[i] || timeouts[i]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// `[N, obs_dim]` observations before each step.
    pub observations: Matrix,
    /// `[N, act_dim]` actions.
    pub actions: Matrix,
    /// `[N, obs_dim]` observations after each step, where the file has them.
    pub next_observations: Option<Matrix>,
    /// Ground-truth rewards, where known (reward-free datasets have none).
    pub rewards: Option<Vec<f32>>,
    /// True environment terminations.
    pub terminals: Vec<bool>,
    /// Time-limit truncations (D4RL `timeouts`).
    pub timeouts: Vec<bool>,
    /// MuJoCo qpos before each step (`infos/qpos`).
    pub qpos: Option<Matrix>,
    /// MuJoCo qvel before each step (`infos/qvel`).
    pub qvel: Option<Matrix>,
    /// Other per-row `infos/*` arrays (e.g. maze2d's `infos/goal`).
    pub infos: BTreeMap<String, Matrix>,
    /// Scalars of `metadata/*`.
    pub metadata: BTreeMap<String, MetaValue>,
    /// The layout it was read from.
    pub source: SourceFormat,
    /// The task it records, as far as the loader can tell (a built-in env name, a D4RL id
    /// taken from the file name such as `hopper_medium-v2`, or a Minari `dataset_id`): picks
    /// the normalized-score reference.
    pub task: Option<String>,
}

/// One episode: raw rows `[start, start + len)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Episode {
    /// First raw row.
    pub start: usize,
    /// Number of rows.
    pub len: usize,
    /// It ended by a true termination.
    pub terminal: bool,
    /// It ended by a time limit.
    pub timeout: bool,
}

impl Episode {
    /// One past the last raw row.
    pub fn end(&self) -> usize {
        self.start + self.len
    }
}

/// D4RL `qlearning_dataset`'s rows, as raw row indices (dtr-spec.md §1): raw rows
/// `0 ..= N-2` without the timeout rows, whose `obs[i+1]` belongs to the next episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct QLearningView {
    raw_rows: Vec<usize>,
}

impl QLearningView {
    /// Number of q-learning rows.
    pub fn len(&self) -> usize {
        self.raw_rows.len()
    }

    /// Whether the view is empty.
    pub fn is_empty(&self) -> bool {
        self.raw_rows.is_empty()
    }

    /// The raw row behind q-learning row `q`.
    pub fn to_raw(&self, q: usize) -> Option<usize> {
        self.raw_rows.get(q).copied()
    }

    /// The q-learning row of raw row `raw`, if it is in the view.
    pub fn q_row_of(&self, raw: usize) -> Option<usize> {
        self.raw_rows.binary_search(&raw).ok()
    }

    /// All raw rows, in order.
    pub fn raw_rows(&self) -> &[usize] {
        &self.raw_rows
    }
}

/// The summary `preflab dataset info` prints (DESIGN.md's JSON fields, plus a few more).
#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    /// `d4rl` or `minari`.
    pub format: String,
    /// Number of episodes (a trailing unfinished one included).
    pub episodes: usize,
    /// Number of raw rows.
    pub transitions: usize,
    /// Rows of D4RL's q-learning view.
    pub qlearning_rows: usize,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Lowest episode return (ground truth), if rewards are known.
    pub return_min: Option<f64>,
    /// Mean episode return.
    pub return_mean: Option<f64>,
    /// Highest episode return.
    pub return_max: Option<f64>,
    /// Episodes ended by a termination.
    pub terminal_episodes: usize,
    /// Episodes ended by a time limit.
    pub timeout_episodes: usize,
    /// Whether the float arrays are float64 on disk.
    pub float64: bool,
    /// Whether `infos/qpos` and `infos/qvel` are present.
    pub has_qpos: bool,
    /// Whether ground-truth rewards are present.
    pub has_rewards: bool,
    /// The task whose reference returns normalize the scores, if known.
    pub score_task: Option<String>,
    /// Mean episode return on the normalized scale (0 random, 100 expert), if known.
    pub normalized_score_mean: Option<f64>,
    /// Whether the file had `timeouts` (D4RL v0 files do not: their episodes then only end at
    /// terminals, unlike D4RL's own split by `max_episode_steps`).
    pub has_timeouts: bool,
    /// Scalars of `metadata/*`.
    pub metadata: BTreeMap<String, MetaValue>,
}

impl Dataset {
    /// An in-memory dataset of `observations` and `actions` (same row count): one unfinished
    /// episode (no terminals, no timeouts), no rewards or optional arrays.
    pub fn from_rows(observations: Matrix, actions: Matrix) -> Dataset {
        let n = observations.rows();
        Dataset {
            observations,
            actions,
            next_observations: None,
            rewards: None,
            terminals: vec![false; n],
            timeouts: vec![false; n],
            qpos: None,
            qvel: None,
            infos: BTreeMap::new(),
            metadata: BTreeMap::new(),
            source: SourceFormat::Memory,
            task: None,
        }
    }

    /// Number of raw rows.
    pub fn len(&self) -> usize {
        self.terminals.len()
    }

    /// Bytes its arrays take in memory (what a cache of datasets counts).
    pub fn memory_bytes(&self) -> u64 {
        let m = |x: &Matrix| x.data.len() as u64 * 4;
        let opt = |x: &Option<Matrix>| x.as_ref().map_or(0, m);
        m(&self.observations)
            + m(&self.actions)
            + opt(&self.next_observations)
            + opt(&self.qpos)
            + opt(&self.qvel)
            + self.infos.values().map(m).sum::<u64>()
            + self.rewards.as_ref().map_or(0, |r| r.len() as u64 * 4)
            + 2 * self.terminals.len() as u64
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.observations.cols
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.actions.cols
    }

    /// Episodes in row order. A trailing run of rows with neither flag is an episode too
    /// (`terminal` and `timeout` both false): the file ended mid-episode.
    pub fn episodes(&self) -> Vec<Episode> {
        let mut out = Vec::new();
        let mut start = 0;
        for i in 0..self.len() {
            if self.terminals[i] || self.timeouts[i] {
                out.push(Episode {
                    start,
                    len: i + 1 - start,
                    terminal: self.terminals[i],
                    timeout: self.timeouts[i] && !self.terminals[i],
                });
                start = i + 1;
            }
        }
        if start < self.len() {
            out.push(Episode { start, len: self.len() - start, terminal: false, timeout: false });
        }
        out
    }

    /// D4RL's q-learning view (`terminate_on_end=False`, the default everyone uses).
    pub fn qlearning_view(&self) -> QLearningView {
        let n = self.len();
        let raw_rows = (0..n.saturating_sub(1)).filter(|&i| !self.timeouts[i]).collect();
        QLearningView { raw_rows }
    }

    /// Ground-truth return of each episode, if rewards are known.
    pub fn episode_returns(&self) -> Option<Vec<f64>> {
        let r = self.rewards.as_ref()?;
        Some(
            self.episodes().iter().map(|e| r[e.start..e.end()].iter().map(|&v| f64::from(v)).sum()).collect(),
        )
    }

    /// The summary printed by `preflab dataset info`.
    pub fn info(&self) -> DatasetInfo {
        let episodes = self.episodes();
        let returns = self.episode_returns().filter(|r| !r.is_empty());
        let stat = |f: fn(&[f64]) -> f64| returns.as_deref().map(f);
        let score = super::score::for_dataset(self);
        let return_mean = stat(|r| r.iter().sum::<f64>() / r.len() as f64);
        DatasetInfo {
            format: match self.source {
                SourceFormat::Minari { .. } => "minari".into(),
                _ => "d4rl".into(),
            },
            episodes: episodes.len(),
            transitions: self.len(),
            qlearning_rows: self.qlearning_view().len(),
            obs_dim: self.obs_dim(),
            act_dim: self.act_dim(),
            return_min: stat(|r| r.iter().copied().fold(f64::INFINITY, f64::min)),
            return_mean,
            return_max: stat(|r| r.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
            terminal_episodes: episodes.iter().filter(|e| e.terminal).count(),
            timeout_episodes: episodes.iter().filter(|e| e.timeout).count(),
            float64: matches!(self.source, SourceFormat::D4rl { float64: true }),
            has_qpos: self.qpos.is_some() && self.qvel.is_some(),
            has_rewards: self.rewards.is_some(),
            has_timeouts: !self.metadata.contains_key(NO_TIMEOUTS),
            normalized_score_mean: score.as_ref().zip(return_mean).map(|((_, r), m)| r.normalize(m)),
            score_task: score.map(|(task, _)| task),
            metadata: self.metadata.clone(),
        }
    }

    /// Checks that every per-row array has `len()` rows and every float is finite. Loaders
    /// call it; it names the first offending key.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let n = self.len();
        let bad = |key: &str, problem: String| Error::BadKey { path: path.into(), key: key.into(), problem };
        let mut mats: Vec<(&str, &Matrix)> =
            vec![("observations", &self.observations), ("actions", &self.actions)];
        if let Some(m) = &self.next_observations {
            mats.push(("next_observations", m));
        }
        if let Some(m) = &self.qpos {
            mats.push(("infos/qpos", m));
        }
        if let Some(m) = &self.qvel {
            mats.push(("infos/qvel", m));
        }
        for (key, m) in mats {
            if m.rows() != n {
                return Err(bad(key, format!("has {} rows, but terminals has {n}", m.rows())));
            }
            if let Some(i) = m.data.iter().position(|v| !v.is_finite()) {
                return Err(bad(key, format!("row {} holds a non-finite value", i / m.cols)));
            }
        }
        if let Some(nx) = &self.next_observations
            && nx.cols != self.obs_dim()
        {
            return Err(bad(
                "next_observations",
                format!("has {} columns, observations has {}", nx.cols, self.obs_dim()),
            ));
        }
        if let Some(r) = &self.rewards {
            if r.len() != n {
                return Err(bad("rewards", format!("has {} rows, but terminals has {n}", r.len())));
            }
            if let Some(i) = r.iter().position(|v| !v.is_finite()) {
                return Err(bad("rewards", format!("row {i} holds a non-finite value")));
            }
        }
        for (key, m) in &self.infos {
            let key = format!("infos/{key}");
            if m.rows() != n {
                return Err(bad(&key, format!("has {} rows, but terminals has {n}", m.rows())));
            }
            if let Some(i) = m.data.iter().position(|v| !v.is_finite()) {
                return Err(bad(&key, format!("row {} holds a non-finite value", i / m.cols)));
            }
        }
        if self.timeouts.len() != n {
            return Err(bad("timeouts", format!("has {} rows, but terminals has {n}", self.timeouts.len())));
        }
        if n == 0 {
            return Err(Error::Invalid { path: path.into(), problem: "holds no rows".into() });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny(terminals: &[bool], timeouts: &[bool]) -> Dataset {
        let n = terminals.len();
        let mut d = Dataset::from_rows(
            Matrix::new(1, (0..n).map(|i| i as f32).collect()),
            Matrix::new(1, vec![0.0; n]),
        );
        d.rewards = Some(vec![1.0; n]);
        d.terminals = terminals.to_vec();
        d.timeouts = timeouts.to_vec();
        d
    }

    #[test]
    fn qlearning_view_drops_timeouts_and_the_last_row() {
        // rows: 0 1 2(timeout) 3 4(terminal) 5 6
        let f = false;
        let d = tiny(&[f, f, f, f, true, f, f], &[f, f, true, f, f, f, f]);
        let q = d.qlearning_view();
        assert_eq!(q.raw_rows(), &[0, 1, 3, 4, 5]);
        assert_eq!(q.to_raw(2), Some(3));
        assert_eq!(q.q_row_of(2), None);
        assert_eq!(q.q_row_of(5), Some(4));
    }

    #[test]
    fn episodes_split_at_terminals_and_timeouts() {
        let f = false;
        let d = tiny(&[f, f, f, f, true, f, f], &[f, f, true, f, f, f, f]);
        let e = d.episodes();
        assert_eq!(e.len(), 3);
        assert_eq!((e[0].start, e[0].len, e[0].timeout), (0, 3, true));
        assert_eq!((e[1].start, e[1].len, e[1].terminal), (3, 2, true));
        assert_eq!((e[2].start, e[2].len, e[2].terminal, e[2].timeout), (5, 2, false, false));
        assert_eq!(d.episode_returns().unwrap(), vec![3.0, 2.0, 2.0]);
    }
}

//! One-step transitions (s, a, r, s', done) of the q-learning view, for the TD baselines
//! (Pb-TD3BC, Pb-IQL), with CORL's state normalization (mean/std over the dataset, std + 1e-3).

use super::trajectories::ActionScale;
use crate::data::Dataset;
use crate::learn::{Error, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// The transitions, row-major.
#[derive(Debug, Clone)]
pub struct Transitions {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Normalized states.
    pub states: Vec<f32>,
    /// Actions in policy units ([−1, 1]).
    pub actions: Vec<f32>,
    /// Rewards (possibly rescaled, see [`Transitions::scale_rewards`]).
    pub rewards: Vec<f32>,
    /// Normalized next states.
    pub next_states: Vec<f32>,
    /// 1 where the transition ends the episode by termination.
    pub dones: Vec<f32>,
    /// State normalization.
    pub norm: StateNorm,
    /// Map from the environment's action box.
    pub action_scale: Option<ActionScale>,
}

/// Per-dimension state mean and std.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateNorm {
    /// Mean.
    pub mean: Vec<f32>,
    /// Std (+ ε).
    pub std: Vec<f32>,
}

impl StateNorm {
    /// Normalizes `obs` in place.
    pub fn apply(&self, obs: &mut [f32]) {
        for (d, v) in obs.iter_mut().enumerate() {
            *v = (*v - self.mean[d]) / self.std[d];
        }
    }
}

/// A sampled batch, row-major.
#[derive(Debug, Clone)]
pub struct TransitionBatch {
    /// Rows.
    pub batch: usize,
    /// `[B, O]`.
    pub states: Vec<f32>,
    /// `[B, A]`.
    pub actions: Vec<f32>,
    /// `[B]`.
    pub rewards: Vec<f32>,
    /// `[B, O]`.
    pub next_states: Vec<f32>,
    /// `[B]`.
    pub dones: Vec<f32>,
}

impl Transitions {
    /// The q-learning view of `ds` (with `ds.rewards` as the reward), states normalized with
    /// std + `eps` (CORL: 1e-3), actions mapped by `action_scale` and clipped to ±`clip`.
    pub fn build(
        ds: &Dataset,
        action_scale: Option<ActionScale>,
        eps: f32,
        clip: f32,
    ) -> Result<Transitions> {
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
        let mut t = Transitions {
            obs_dim: o,
            act_dim: a,
            states: Vec::with_capacity(rows.len() * o),
            actions: Vec::with_capacity(rows.len() * a),
            rewards: Vec::with_capacity(rows.len()),
            next_states: Vec::with_capacity(rows.len() * o),
            dones: Vec::with_capacity(rows.len()),
            norm: StateNorm { mean: vec![0.0; o], std: vec![0.0; o] },
            action_scale,
        };
        for &r in rows {
            t.states.extend_from_slice(ds.observations.row(r));
            let next = match &ds.next_observations {
                Some(n) => n.row(r),
                None => ds.observations.row(r + 1),
            };
            t.next_states.extend_from_slice(next);
            let mut act = ds.actions.row(r).to_vec();
            if let Some(sc) = &t.action_scale {
                sc.to_unit(&mut act);
            }
            t.actions.extend(act.iter().map(|x| x.clamp(-clip, clip)));
            t.rewards.push(rewards[r]);
            t.dones.push(if ds.terminals[r] { 1.0 } else { 0.0 });
        }
        let n = rows.len() as f64;
        for d in 0..o {
            let mean = t.states.iter().skip(d).step_by(o).map(|v| f64::from(*v)).sum::<f64>() / n;
            let var =
                t.states.iter().skip(d).step_by(o).map(|v| (f64::from(*v) - mean).powi(2)).sum::<f64>() / n;
            t.norm.mean[d] = mean as f32;
            t.norm.std[d] = var.sqrt() as f32 + eps;
        }
        for row in t.states.chunks_exact_mut(o).chain(t.next_states.chunks_exact_mut(o)) {
            t.norm.apply(row);
        }
        Ok(t)
    }

    /// Rows.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// CORL's `modify_reward` for locomotion: r · 1000 / (max return − min return) over the
    /// dataset's episodes (`returns`). Returns the factor.
    pub fn scale_rewards(&mut self, returns: &[f64]) -> f32 {
        let (lo, hi) =
            returns.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| (l.min(*r), h.max(*r)));
        let span = hi - lo;
        let factor = if span.is_finite() && span > 0.0 { (1000.0 / span) as f32 } else { 1.0 };
        self.rewards.iter_mut().for_each(|r| *r *= factor);
        factor
    }

    /// `batch` rows drawn uniformly with replacement.
    pub fn sample<R: Rng>(&self, rng: &mut R, batch: usize) -> TransitionBatch {
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut b = TransitionBatch {
            batch,
            states: Vec::with_capacity(batch * o),
            actions: Vec::with_capacity(batch * a),
            rewards: Vec::with_capacity(batch),
            next_states: Vec::with_capacity(batch * o),
            dones: Vec::with_capacity(batch),
        };
        for _ in 0..batch {
            let i = rng.random_range(0..self.len());
            b.states.extend_from_slice(&self.states[i * o..(i + 1) * o]);
            b.actions.extend_from_slice(&self.actions[i * a..(i + 1) * a]);
            b.rewards.push(self.rewards[i]);
            b.next_states.extend_from_slice(&self.next_states[i * o..(i + 1) * o]);
            b.dones.push(self.dones[i]);
        }
        b
    }
}

//! One Gymnasium environment behind preflab's [`Env`] trait: a batch of one.

use super::protocol::*;
use super::*;
use crate::envs::{Env, EnvSpec, Frame, Result, Step, check_state};
use std::time::Duration;

/// One Gymnasium environment behind preflab's [`Env`] trait: a worker with a batch of one.
/// The MuJoCo state comes back with every reply, so [`Env::state`] asks nothing.
#[derive(Debug)]
pub struct GymEnv {
    batch: GymBatch,
    /// Framed on the first picture asked for (rollouts that draw nothing never ask).
    drawing: Option<Drawing>,
    state: Vec<f64>,
}

impl GymEnv {
    /// Starts a worker for `id` (without `gym:`).
    pub fn spawn(id: &str) -> Result<GymEnv> {
        GymEnv::spawn_with(&python(), id)
    }

    /// [`GymEnv::spawn`] with the interpreter `py`.
    pub fn spawn_with(py: &str, id: &str) -> Result<GymEnv> {
        let batch = GymBatch::spawn_with(py, id, 1)?;
        let state = batch.info.qpos0.iter().copied().chain(std::iter::repeat_n(0.0, batch.info.nv)).collect();
        Ok(GymEnv { batch, drawing: None, state })
    }

    /// The worker's process id (tests kill it).
    pub fn pid(&self) -> u32 {
        self.batch.pid()
    }

    /// See [`GymBatch::set_reply_timeout`].
    pub fn set_reply_timeout(&mut self, limit: Option<Duration>) {
        self.batch.set_reply_timeout(limit);
    }

    /// The model and versions.
    pub fn info(&self) -> &GymInfo {
        self.batch.info()
    }

    /// Whether the worker has failed for good.
    pub fn is_dead(&self) -> bool {
        self.batch.is_dead()
    }
}

impl Env for GymEnv {
    fn spec(&self) -> &EnvSpec {
        self.batch.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>> {
        let (obs, state) = self.batch.reset(&[Some(seed)])?.remove(0);
        self.state = state;
        Ok(obs)
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>> {
        let obs = self.batch.set_state(0, state)?;
        self.state = state.to_vec();
        Ok(obs)
    }

    fn state(&self) -> Vec<f64> {
        self.state.clone()
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        let s = self.batch.step(&[Some(action)])?.remove(0).expect("an active env answers");
        self.state = s.state;
        Ok(s.step)
    }

    fn frame(&mut self) -> Result<Frame> {
        if self.batch.info.rendered() {
            // The live environment as its renderer sees it (its state may not be settable).
            return Ok(self.batch.snapshots(&[0])?.remove(0));
        }
        let now = self.state.clone();
        Ok(self.frames_of(std::slice::from_ref(&now))?.remove(0))
    }

    fn frames_of(&mut self, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        if self.batch.info.rendered() {
            return self.batch.pictures(states);
        }
        let nq = self.batch.info.nq;
        let mut qpos = Vec::with_capacity(states.len() * nq);
        for s in states {
            check_state(self.batch.spec(), s)?;
            qpos.extend_from_slice(&s[..nq]);
        }
        if self.drawing.is_none() {
            self.drawing = Some(Drawing::new(&mut self.batch)?);
        }
        self.drawing.as_ref().expect("framed above").frames(&mut self.batch, &qpos)
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        let nq = self.batch.info.nq;
        (self.state[..nq].to_vec(), self.state[nq..].to_vec())
    }
}

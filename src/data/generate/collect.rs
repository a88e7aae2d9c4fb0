//! Rows collected from an environment under a controller, episode by episode, with the
//! degradations that make `medium` and `medium-replay`.

use super::*;
use crate::data::Result;
use crate::envs::{self, Env};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Rolls out behaviour episodes and collects rows.
pub(super) struct Collector {
    pub(super) env: Box<dyn Env>,
    pub(super) controller: Controller,
    pub(super) rng: ChaCha8Rng,
    pub(super) rows: Rows,
}

#[derive(Default)]
pub(super) struct Rows {
    pub(super) obs: Vec<f32>,
    pub(super) next: Vec<f32>,
    pub(super) act: Vec<f32>,
    pub(super) rew: Vec<f32>,
    pub(super) term: Vec<bool>,
    pub(super) timeout: Vec<bool>,
    pub(super) qpos: Vec<f32>,
    pub(super) qvel: Vec<f32>,
    pub(super) goal: Vec<f32>,
    pub(super) returns: Vec<f64>,
}

impl Rows {
    /// One transition: the observation and action, the step's next observation and reward,
    /// the state before the step, and the behaviour's waypoint target (mazes).
    pub(super) fn record(
        &mut self,
        obs: &[f64],
        a: &[f64],
        step: &envs::Step,
        qpos: &[f64],
        qvel: &[f64],
        goal: Option<[f64; 2]>,
    ) {
        let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
        self.obs.extend(f(obs));
        self.next.extend(f(&step.obs));
        self.act.extend(f(a));
        self.rew.push(step.reward as f32);
        self.qpos.extend(f(qpos));
        self.qvel.extend(f(qvel));
        if let Some(g) = goal {
            self.goal.extend(f(&g));
        }
    }
}

impl Collector {
    pub(super) fn new(env: &str, seed: u64) -> Result<Collector> {
        let env = envs::make(env)?;
        let controller = Controller::for_env(env.as_ref())?;
        Ok(Collector { env, controller, rng: ChaCha8Rng::seed_from_u64(seed), rows: Rows::default() })
    }

    /// Runs one episode at `skill`, stopping early after `max_rows` rows (then the last row is
    /// marked as a timeout: the data ends there).
    pub(super) fn episode(&mut self, skill: Skill, max_rows: usize) -> Result<usize> {
        let seed = self.rng.random::<u64>();
        let mut obs = self.env.reset(seed)?;
        self.controller.new_target(&mut self.rng, skill.goal_prob);
        let spec = self.env.spec().clone();
        let mut ret = 0.0;
        let mut n = 0;
        loop {
            let mut a = self.controller.act(&obs, &mut self.rng, skill.goal_prob);
            a.iter_mut().for_each(|v| *v *= skill.gain);
            let random = self.rng.random::<f64>() < skill.epsilon;
            for (i, ai) in a.iter_mut().enumerate() {
                let (lo, hi) = (spec.action_space.low[i], spec.action_space.high[i]);
                if random {
                    *ai = self.rng.random_range(lo..=hi);
                } else if skill.noise > 0.0 {
                    let z: f64 = self.rng.sample(StandardNormal);
                    *ai = (*ai + z * skill.noise * 0.5 * (hi - lo)).clamp(lo, hi);
                }
                *ai = f64::from(*ai as f32);
            }
            let (qpos, qvel) = self.env.qpos_qvel();
            let step = self.env.step(&a)?;
            self.rows.record(&obs, &a, &step, &qpos, &qvel, self.controller.target());
            let r = &mut self.rows;
            ret += step.reward;
            n += 1;
            let done = step.terminated || step.truncated || n == max_rows;
            r.term.push(step.terminated);
            r.timeout.push(done && !step.terminated);
            if done {
                r.returns.push(ret);
                return Ok(n);
            }
            obs = step.obs;
        }
    }
}

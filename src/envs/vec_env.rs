//! N copies of one environment stepped together, for evaluations that decide every episode's
//! action in one forward pass of the policy (`learn::evaluate`).
//!
//! Built-in environments are plain structs, so a batch is N of them; a Gymnasium one is one
//! worker holding N environments ([`GymBatch`]), so a step of the whole batch is one round trip
//! to Python rather than N. Either way each copy keeps its own seed and step count: an
//! episode's trajectory is the same whether it runs alone or beside others.

use super::gym::Drawing;
use super::gym::{self, GymBatch, MAX_BATCH};
use super::{Env, EnvSpec, Error, Frame, Result, Step, check_action};

/// The most copies one batch holds (a Gymnasium worker's limit; built-in environments are
/// held to it too, so what a request can ask for is the same for both).
pub const MAX_ENVS: usize = MAX_BATCH;

/// N environments of one kind, reset and stepped together; a copy whose action is `None`
/// keeps still.
pub struct VecEnv {
    spec: EnvSpec,
    inner: Inner,
}

enum Inner {
    Local(Vec<Box<dyn Env>>),
    Gym {
        batch: Box<GymBatch>,
        /// MuJoCo state `qpos ++ qvel` of each copy, as the last reply left it.
        states: Vec<Vec<f64>>,
        /// Framed on the first picture asked for.
        drawing: Option<Drawing>,
    },
}

impl VecEnv {
    /// `n` copies of environment `name` (a built-in name or `gym:<id>`, one worker for all).
    pub fn make(name: &str, n: usize) -> Result<VecEnv> {
        if !(1..=MAX_ENVS).contains(&n) {
            return Err(Error::BadState {
                env: name.to_string(),
                problem: format!("a batch holds 1 to {MAX_ENVS} environments, not {n}"),
            });
        }
        if let Some(id) = name.strip_prefix(gym::PREFIX) {
            let batch = GymBatch::spawn(id, n)?;
            let spec = batch.spec().clone();
            super::remember_spec(&spec);
            let info = batch.info();
            let state0: Vec<f64> =
                info.qpos0.iter().copied().chain(std::iter::repeat_n(0.0, info.nv)).collect();
            return Ok(VecEnv {
                spec,
                inner: Inner::Gym { batch: Box::new(batch), states: vec![state0; n], drawing: None },
            });
        }
        let envs = (0..n).map(|_| super::make(name)).collect::<Result<Vec<_>>>()?;
        Ok(VecEnv { spec: envs[0].spec().clone(), inner: Inner::Local(envs) })
    }

    /// Name, spaces, limits (the same for every copy).
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Copies in the batch.
    pub fn len(&self) -> usize {
        match &self.inner {
            Inner::Local(envs) => envs.len(),
            Inner::Gym { batch, .. } => batch.len(),
        }
    }

    /// Whether the batch is empty (never: [`VecEnv::make`] refuses 0).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Resets the copies whose seed is `Some`; returns their observations (`None` for the rest).
    pub fn reset(&mut self, seeds: &[Option<u64>]) -> Result<Vec<Option<Vec<f64>>>> {
        self.check_len(seeds.len(), "seeds")?;
        match &mut self.inner {
            Inner::Local(envs) => {
                envs.iter_mut().zip(seeds).map(|(env, seed)| seed.map(|s| env.reset(s)).transpose()).collect()
            }
            Inner::Gym { batch, states, .. } => {
                let all = batch.reset(seeds)?;
                Ok(all
                    .into_iter()
                    .zip(seeds)
                    .zip(states.iter_mut())
                    .map(|(((obs, state), seed), kept)| {
                        seed.map(|_| {
                            *kept = state;
                            obs
                        })
                    })
                    .collect())
            }
        }
    }

    /// Steps the copies whose action is `Some`; returns their steps (`None` for the rest).
    pub fn step(&mut self, actions: &[Option<&[f64]>]) -> Result<Vec<Option<Step>>> {
        self.check_len(actions.len(), "actions")?;
        match &mut self.inner {
            Inner::Local(envs) => envs
                .iter_mut()
                .zip(actions)
                .enumerate()
                .map(|(i, (env, action))| match action {
                    Some(a) => {
                        check_action(&self.spec, i, a)?;
                        env.step(a).map(Some)
                    }
                    None => Ok(None),
                })
                .collect(),
            Inner::Gym { batch, states, .. } => {
                let all = batch.step(actions)?;
                Ok(all
                    .into_iter()
                    .zip(states.iter_mut())
                    .map(|(s, kept)| {
                        s.map(|s| {
                            *kept = s.state;
                            s.step
                        })
                    })
                    .collect())
            }
        }
    }

    /// Pictures of the copies `which`, in that order (a Gymnasium batch draws them all in one
    /// kinematics call).
    pub fn frames(&mut self, which: &[usize]) -> Result<Vec<Frame>> {
        if let Some(&i) = which.iter().find(|&&i| i >= self.len()) {
            return Err(Error::BadState {
                env: self.spec.name.clone(),
                problem: format!("environment {i} of a batch of {}", self.len()),
            });
        }
        match &mut self.inner {
            Inner::Local(envs) => which.iter().map(|&i| envs[i].frame()).collect(),
            Inner::Gym { batch, states, drawing } => {
                if which.is_empty() {
                    return Ok(Vec::new());
                }
                if batch.info().rendered() {
                    return batch.snapshots(which);
                }
                if drawing.is_none() {
                    *drawing = Some(Drawing::new(batch)?);
                }
                let nq = batch.info().nq;
                let qpos: Vec<f64> = which.iter().flat_map(|&i| states[i][..nq].iter().copied()).collect();
                drawing.as_ref().expect("framed above").frames(batch, &qpos)
            }
        }
    }

    fn check_len(&self, got: usize, what: &str) -> Result<()> {
        if got != self.len() {
            return Err(Error::BadState {
                env: self.spec.name.clone(),
                problem: format!("{got} {what} for a batch of {}", self.len()),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each copy of a batch follows the trajectory it would alone, whatever the others do.
    #[test]
    fn a_copy_steps_as_it_would_alone() {
        for name in ["pendulum", "point-maze-umaze"] {
            let mut batch = VecEnv::make(name, 3).unwrap();
            let mut alone = super::super::make(name).unwrap();
            let obs = batch.reset(&[Some(7), Some(8), Some(9)]).unwrap();
            assert_eq!(obs[1].as_deref(), Some(&alone.reset(8).unwrap()[..]));
            let dim = batch.spec().action_space.dim();
            for t in 0..20 {
                let a: Vec<f64> = vec![0.3 * ((t % 5) as f64 - 2.0) / 2.0; dim];
                let other = vec![-0.5; dim];
                // Copy 0 keeps still on odd steps; copy 2 gets other actions.
                let acts = [(t % 2 == 0).then_some(&a[..]), Some(&a[..]), Some(&other[..])];
                let steps = batch.step(&acts).unwrap();
                assert_eq!(steps[0].is_some(), t % 2 == 0);
                assert_eq!(steps[1].as_ref(), Some(&alone.step(&a).unwrap()), "{name} step {t}");
            }
            assert_eq!(batch.frames(&[1]).unwrap()[0], alone.frame().unwrap());
        }
    }

    #[test]
    fn wrong_sizes_are_named() {
        assert!(VecEnv::make("pendulum", 0).err().unwrap().to_string().contains("1 to 256"));
        assert!(VecEnv::make("pendulum", 257).is_err());
        let mut b = VecEnv::make("pendulum", 2).unwrap();
        assert!(b.reset(&[Some(0)]).unwrap_err().to_string().contains("1 seeds for a batch of 2"));
        b.reset(&[Some(0), Some(1)]).unwrap();
        let err = b.step(&[Some(&[0.0, 1.0][..]), None]).unwrap_err().to_string();
        assert!(err.contains("action 0") && err.contains("expected 1"), "{err}");
        assert!(b.frames(&[2]).unwrap_err().to_string().contains("environment 2 of a batch of 2"));
    }
}

//! Policy evaluation: N episodes in an environment, returns and D4RL-normalized scores with
//! their standard error, the seeds recorded, optionally every episode written as an MCAP file
//! (dtr-spec.md §12: the authors report the normalized *mean* return of 10 episodes).
//!
//! Episode e resets the environment with seed `seed + e` (Gymnasium's `reset(seed=…)`), and
//! the policy's own randomness (candidate noise, softmax sampling) with the same number, so an
//! evaluation is reproducible episode by episode.
//!
//! The episodes run side by side, up to [`PARALLEL`] at a time: one [`VecEnv`] steps them all
//! and the policy decides every running episode's action in one call ([`Policy::act_batch`]:
//! for DTR one forward pass over every episode's K-RTG candidates). An episode's own draws come
//! from its own seed, so its trajectory is the same as if it ran alone.

use super::dtr::{Decision, DtrPolicy};
use crate::data::score::ScoreRef;
use crate::envs::VecEnv;
use crate::learn::{Error, Result};
use crate::rollouts::{self, EpisodeWriter, IndexEntry, StepRecord};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Revision of the evaluator, for the results' records: raise it when a change alters an
/// episode's seeds, its score or its normalization.
pub const REVISION: u32 = 1;

/// The most episodes stepped side by side; more run in waves of this many.
pub const PARALLEL: usize = 64;

/// Anything that picks actions from observations, for one episode or many side by side.
pub trait Policy {
    /// Starts one episode per seed, numbered by their place in `seeds`; episodes started
    /// before are forgotten. A seed drives that episode's own randomness only.
    fn reset_batch(&mut self, seeds: &[u64]);
    /// One decision for each of `episodes` (numbers from the last [`Policy::reset_batch`],
    /// ascending, no repeats) at its observation in `obs`, in the same order.
    fn act_batch(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision>;
    /// Starts a single episode.
    fn reset(&mut self, seed: u64) {
        self.reset_batch(&[seed]);
    }
    /// The single episode's action for an observation.
    fn act(&mut self, obs: &[f32]) -> Decision {
        self.act_batch(&[0], &[obs]).pop().expect("one decision per episode asked for")
    }
}

impl Policy for DtrPolicy {
    fn reset_batch(&mut self, seeds: &[u64]) {
        DtrPolicy::reset_batch(self, seeds)
    }
    fn act_batch(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision> {
        DtrPolicy::act_batch(self, episodes, obs)
    }
}

/// One evaluated episode.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeResult {
    /// Episode number.
    pub episode: usize,
    /// The environment seed.
    pub seed: u64,
    /// Undiscounted return.
    pub r#return: f64,
    /// Steps taken.
    pub steps: usize,
    /// Ended by the environment (goal) rather than the step limit.
    pub terminated: bool,
    /// Normalized score of this return, in percent.
    pub normalized_score: Option<f64>,
    /// Its MCAP file, when written.
    pub mcap: Option<String>,
}

/// What an evaluation found.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EvalReport {
    /// The environment.
    pub env: String,
    /// Episodes run.
    pub episodes: usize,
    /// First seed (episode e used seed + e).
    pub seed: u64,
    /// Mean return.
    pub return_mean: f64,
    /// Population standard deviation of the returns.
    pub return_std: f64,
    /// The normalized score of the mean return (D4RL's number), in percent.
    pub normalized_score_mean: Option<f64>,
    /// Standard deviation of the per-episode normalized scores.
    pub normalized_score_std: Option<f64>,
    /// Standard error of the mean return: the sample standard deviation over √episodes
    /// (`None` for one episode).
    #[serde(default)]
    pub return_se: Option<f64>,
    /// Standard error of the normalized score of the mean return.
    #[serde(default)]
    pub normalized_score_se: Option<f64>,
    /// Every episode.
    pub results: Vec<EpisodeResult>,
    /// Environment steps per second, policy included.
    pub steps_per_second: f64,
    /// Seconds of policy time per action taken (a batched decision's time shared among the
    /// episodes it served).
    pub seconds_per_action: f64,
    /// Wall seconds of the whole evaluation.
    #[serde(default)]
    pub seconds: f64,
}

/// Where and how to log rollouts.
pub struct McapOptions<'a> {
    /// The folder that receives `episode-NNNN.mcap` and `index.json`.
    pub dir: &'a Path,
    /// Free-form policy description for the metadata (run folder, bundle, algorithm).
    pub policy: String,
}

/// Runs `episodes` episodes of `env_name` under `policy`, [`PARALLEL`] at a time.
pub fn evaluate(
    env_name: &str,
    policy: &mut dyn Policy,
    episodes: usize,
    seed: u64,
    score: Option<ScoreRef>,
    mcap: Option<McapOptions<'_>>,
) -> Result<EvalReport> {
    if episodes == 0 {
        return Err(Error::invalid("episodes must be at least 1"));
    }
    let width = episodes.min(PARALLEL);
    let mut env = VecEnv::make(env_name, width).map_err(|e| Error::Env(e.to_string()))?;
    if let Some(m) = &mcap {
        std::fs::create_dir_all(m.dir).map_err(|e| Error::file(m.dir, e))?;
    }
    let t0 = std::time::Instant::now();
    let mut act_seconds = 0.0;
    let mut results = Vec::with_capacity(episodes);
    let mut index = Vec::new();
    for first in (0..episodes).step_by(width) {
        let wave = Wave::run(&mut env, policy, env_name, first..episodes.min(first + width), seed, &mcap)?;
        act_seconds += wave.act_seconds;
        for (e, ep) in wave.episodes.into_iter().enumerate() {
            let episode = first + e;
            if let Some(file) = &ep.mcap {
                index.push(IndexEntry {
                    episode,
                    file: file.clone(),
                    seed: seed + episode as u64,
                    r#return: ep.r#return,
                    steps: ep.steps,
                });
            }
            results.push(EpisodeResult {
                episode,
                seed: seed + episode as u64,
                r#return: ep.r#return,
                steps: ep.steps,
                terminated: ep.terminated,
                normalized_score: score.map(|s| s.normalize(ep.r#return)),
                mcap: ep.mcap,
            });
        }
    }
    if let Some(m) = &mcap {
        let meta =
            serde_json::json!({ "env": env_name, "seed": seed, "episodes": episodes, "policy": m.policy });
        rollouts::write_index(m.dir, &meta, &index).map_err(|e| Error::file(m.dir, e))?;
    }
    let returns: Vec<f64> = results.iter().map(|r| r.r#return).collect();
    let (return_mean, return_std) = mean_std(&returns);
    let return_se = standard_error(&returns);
    let norm: Option<Vec<f64>> = results.iter().map(|r| r.normalized_score).collect();
    let total_steps: usize = results.iter().map(|r| r.steps).sum();
    let elapsed = t0.elapsed().as_secs_f64();
    Ok(EvalReport {
        env: env_name.to_string(),
        episodes,
        seed,
        return_mean,
        return_std,
        normalized_score_mean: score.map(|s| s.normalize(return_mean)),
        normalized_score_std: norm.as_ref().map(|n| mean_std(n).1),
        return_se,
        normalized_score_se: norm.as_ref().and_then(|n| standard_error(n)),
        results,
        steps_per_second: total_steps as f64 / elapsed.max(1e-9),
        seconds_per_action: act_seconds / total_steps.max(1) as f64,
        seconds: elapsed,
    })
}

/// One finished episode of a wave.
struct Finished {
    r#return: f64,
    steps: usize,
    terminated: bool,
    mcap: Option<String>,
}

/// Episodes `range` run side by side in the first `range.len()` copies of `env`.
struct Wave {
    episodes: Vec<Finished>,
    act_seconds: f64,
}

impl Wave {
    fn run(
        env: &mut VecEnv,
        policy: &mut dyn Policy,
        env_name: &str,
        range: std::ops::Range<usize>,
        seed: u64,
        mcap: &Option<McapOptions<'_>>,
    ) -> Result<Wave> {
        let err = |e: crate::envs::Error| Error::Env(e.to_string());
        let write_err = |e: crate::rollouts::Error| {
            Error::file(mcap.as_ref().map_or(std::path::Path::new("."), |m| m.dir), e)
        };
        let n = range.len();
        let spec = env.spec().clone();
        let seeds: Vec<u64> = range.clone().map(|e| seed + e as u64).collect();
        let mut slot_seeds: Vec<Option<u64>> = vec![None; env.len()];
        slot_seeds[..n].iter_mut().zip(&seeds).for_each(|(s, x)| *s = Some(*x));
        let mut obs: Vec<Vec<f64>> =
            env.reset(&slot_seeds).map_err(err)?.into_iter().take(n).flatten().collect();
        policy.reset_batch(&seeds);
        let mut writers: Vec<Option<EpisodeWriter>> = Vec::with_capacity(n);
        if let Some(m) = mcap {
            let frames = env.frames(&(0..n).collect::<Vec<_>>()).map_err(err)?;
            for (i, frame) in frames.iter().enumerate() {
                let e = range.start + i;
                let meta = BTreeMap::from([
                    ("env".to_string(), env_name.to_string()),
                    ("episode".to_string(), e.to_string()),
                    ("seed".to_string(), seeds[i].to_string()),
                    ("policy".to_string(), m.policy.clone()),
                ]);
                let path = m.dir.join(format!("episode-{e:04}.mcap"));
                let mut w = EpisodeWriter::create(&path, meta).map_err(|e| Error::file(&path, e))?;
                w.frame(0, frame).map_err(|e| Error::file(&path, e))?;
                writers.push(Some(w));
            }
        } else {
            writers.resize_with(n, || None);
        }
        let mut returns = vec![0.0; n];
        let mut steps = vec![0usize; n];
        let mut ended: Vec<Option<bool>> = vec![None; n];
        let mut running: Vec<usize> = (0..n).collect();
        let mut act_seconds = 0.0;
        while !running.is_empty() {
            let o32: Vec<Vec<f32>> =
                running.iter().map(|&i| obs[i].iter().map(|v| *v as f32).collect()).collect();
            let refs: Vec<&[f32]> = o32.iter().map(Vec::as_slice).collect();
            let ta = std::time::Instant::now();
            let decisions = policy.act_batch(&running, &refs);
            act_seconds += ta.elapsed().as_secs_f64();
            let mut actions: Vec<Option<Vec<f64>>> = vec![None; env.len()];
            for (&i, d) in running.iter().zip(&decisions) {
                actions[i] = Some(
                    d.action
                        .iter()
                        .zip(spec.action_space.low.iter().zip(&spec.action_space.high))
                        .map(|(a, (lo, hi))| f64::from(*a).clamp(*lo, *hi))
                        .collect(),
                );
            }
            let refs: Vec<Option<&[f64]>> = actions.iter().map(|a| a.as_deref()).collect();
            let results = env.step(&refs).map_err(err)?;
            let frames = if mcap.is_some() { env.frames(&running).map_err(err)? } else { Vec::new() };
            for (j, (&i, d)) in running.iter().zip(&decisions).enumerate() {
                let step = results[i].as_ref().expect("a running copy was stepped");
                returns[i] += step.reward;
                if let Some(w) = writers[i].as_mut() {
                    w.step(&StepRecord {
                        t: steps[i],
                        observation: obs[i].clone(),
                        action: actions[i].clone().expect("set above"),
                        reward: step.reward,
                        q: d.q.map(f64::from),
                        rtg: d.rtg,
                        terminated: step.terminated,
                        truncated: step.truncated,
                    })
                    .map_err(write_err)?;
                    w.frame(steps[i] + 1, &frames[j]).map_err(write_err)?;
                }
                steps[i] += 1;
                obs[i] = step.obs.clone();
                if step.terminated || step.truncated || steps[i] >= spec.max_episode_steps {
                    ended[i] = Some(step.terminated);
                }
            }
            running.retain(|&i| ended[i].is_none());
        }
        let mut episodes = Vec::with_capacity(n);
        for (i, w) in writers.into_iter().enumerate() {
            let mcap = match w {
                Some(w) => {
                    let p = w.finish().map_err(write_err)?;
                    Some(p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string())
                }
                None => None,
            };
            episodes.push(Finished {
                r#return: returns[i],
                steps: steps[i],
                terminated: ended[i].unwrap_or(false),
                mcap,
            });
        }
        Ok(Wave { episodes, act_seconds })
    }
}

/// The standard error of the mean of `x`: sample standard deviation over √n (`None` for
/// fewer than two values).
pub fn standard_error(x: &[f64]) -> Option<f64> {
    let n = x.len();
    if n < 2 {
        return None;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    Some((var / n as f64).sqrt())
}

/// Mean and population standard deviation.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    (mean, (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::generate::{GenerateConfig, PolicyKind, generate};
    use crate::learn::dtr::{DtrConfig, DtrTrainer, Selection};
    use crate::learn::run::trainer_policy;
    use crate::learn::td3bc::{Td3Bc, Td3BcConfig};
    use crate::learn::trajectories::{Segmentation, Trajectories};
    use crate::learn::transitions::Transitions;

    const ENV: &str = "point-maze-umaze-dense";

    fn dataset() -> crate::data::Dataset {
        let cfg = GenerateConfig { env: ENV.into(), policy: PolicyKind::MediumReplay, steps: 3000, seed: 0 };
        generate(&cfg, &mut |_| {}).unwrap()
    }

    /// A tiny DTR (or Pb-DT) trained for a few steps, so that its actions depend on the
    /// history and the candidates' scores differ.
    fn dtr(selection: Selection, critic: bool) -> DtrPolicy {
        let ds = dataset();
        let mut c = DtrConfig {
            embed_dim: 16,
            n_layer: 1,
            n_head: 2,
            n_inner: 32,
            context_len: 4,
            batch_size: 8,
            critic_hidden: 16,
            steps: 20,
            selection,
            segmentation: Segmentation::Episodes,
            max_ep_len: 300,
            rtg_decrement_steps: 300,
            ..Default::default()
        };
        if !critic {
            c = c.as_plain_dt();
        }
        let data = Trajectories::build(&ds, c.segmentation, c.chunk_len, 0.999, None).unwrap();
        let mut t = DtrTrainer::new(c, data).unwrap();
        for _ in 0..20 {
            t.train_step();
        }
        trainer_policy(&t)
    }

    fn td3bc() -> Box<dyn Policy> {
        let cfg = Td3BcConfig { steps: 20, batch_size: 16, hidden: 16, ..Default::default() };
        let data = Transitions::build(&dataset(), None, 1e-3, 1.0).unwrap();
        let mut t = Td3Bc::new(cfg, data, &[]).unwrap();
        for _ in 0..20 {
            t.train_step();
        }
        Box::new(t.policy())
    }

    /// Issue 22, item 1: episodes run side by side follow exactly the trajectories they follow
    /// alone (each episode's noise and sampling come from its own seed), for every policy kind.
    #[test]
    fn side_by_side_episodes_follow_the_trajectories_they_follow_alone() {
        let policies: Vec<(&str, Box<dyn Policy>)> = vec![
            ("DTR softmax", Box::new(dtr(Selection::Softmax, true))),
            ("DTR argmax", Box::new(dtr(Selection::Argmax, true))),
            ("Pb-DT", Box::new(dtr(Selection::Argmax, false))),
            ("Pb-TD3BC", td3bc()),
        ];
        for (name, mut p) in policies {
            let together = evaluate(ENV, p.as_mut(), 6, 40, None, None).unwrap();
            for e in 0..6 {
                let alone = evaluate(ENV, p.as_mut(), 1, 40 + e as u64, None, None).unwrap();
                let (a, b) = (&together.results[e], &alone.results[0]);
                assert_eq!(
                    (a.seed, a.steps, a.terminated),
                    (b.seed, b.steps, b.terminated),
                    "{name} episode {e}"
                );
                assert!(
                    (a.r#return - b.r#return).abs() < 1e-9,
                    "{name} episode {e}: {} vs {}",
                    a.r#return,
                    b.r#return
                );
            }
        }
    }

    /// Counts how a policy is asked: every call's episodes.
    struct Counting<P: Policy + ?Sized> {
        inner: Box<P>,
        calls: Vec<Vec<usize>>,
    }

    impl<P: Policy + ?Sized> Policy for Counting<P> {
        fn reset_batch(&mut self, seeds: &[u64]) {
            self.inner.reset_batch(seeds)
        }
        fn act_batch(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision> {
            self.calls.push(episodes.to_vec());
            self.inner.act_batch(episodes, obs)
        }
    }

    /// Issue 22, item 1: one decision call per environment step serves every running episode,
    /// so an evaluation costs the longest episode's steps in calls, not the sum of them.
    #[test]
    fn one_policy_call_per_step_serves_every_running_episode() {
        let mut p = Counting { inner: Box::new(dtr(Selection::Softmax, true)), calls: Vec::new() };
        let r = evaluate(ENV, &mut p, 10, 0, None, None).unwrap();
        let longest = r.results.iter().map(|e| e.steps).max().unwrap();
        assert_eq!(p.calls.len(), longest);
        assert_eq!(p.calls[0], (0..10).collect::<Vec<_>>());
        for (t, call) in p.calls.iter().enumerate() {
            let running: Vec<usize> = (0..10).filter(|&e| r.results[e].steps > t).collect();
            assert_eq!(call, &running, "step {t}");
        }
        // More episodes than run side by side: waves of PARALLEL.
        let mut p = Counting { inner: td3bc(), calls: Vec::new() };
        evaluate(ENV, &mut p, PARALLEL + 3, 0, None, None).unwrap();
        assert_eq!(p.calls[0].len(), PARALLEL);
        assert!(p.calls.iter().any(|c| c == &vec![0, 1, 2]));
    }

    /// The standard error of the score is reported, by the sample standard deviation.
    #[test]
    fn an_evaluation_reports_the_standard_error_of_its_score() {
        let score = crate::data::score::reference(ENV).unwrap();
        let mut p = td3bc();
        let r = evaluate(ENV, p.as_mut(), 5, 3, Some(score), None).unwrap();
        let x: Vec<f64> = r.results.iter().map(|e| e.normalized_score.unwrap()).collect();
        let mean = x.iter().sum::<f64>() / 5.0;
        let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
        assert!((r.normalized_score_se.unwrap() - sd / 5f64.sqrt()).abs() < 1e-9);
        assert!((r.normalized_score_mean.unwrap() - mean).abs() < 1e-9);
        assert_eq!(standard_error(&[1.0]), None);
        assert_eq!(standard_error(&[1.0, 3.0]), Some(1.0));
    }
}

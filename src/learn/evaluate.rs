//! Policy evaluation: N episodes in an environment, returns and D4RL-normalized scores, the
//! seeds recorded, optionally every episode written as an MCAP file (dtr-spec.md §12: the
//! authors report the normalized *mean* return of 10 episodes).
//!
//! Episode e resets the environment with seed `seed + e` (Gymnasium's `reset(seed=…)`), and
//! the policy's own randomness (candidate noise, softmax sampling) with the same number, so an
//! evaluation is reproducible episode by episode.

use super::dtr::{Decision, DtrPolicy};
use crate::data::score::ScoreRef;
use crate::envs;
use crate::rollouts::{self, EpisodeWriter, IndexEntry, StepRecord};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Anything that picks actions from observations.
pub trait Policy {
    /// Starts an episode.
    fn reset(&mut self, seed: u64);
    /// The action for an observation.
    fn act(&mut self, obs: &[f32]) -> Decision;
}

impl Policy for DtrPolicy {
    fn reset(&mut self, seed: u64) {
        DtrPolicy::reset(self, seed)
    }
    fn act(&mut self, obs: &[f32]) -> Decision {
        DtrPolicy::act(self, obs)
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
    /// Every episode.
    pub results: Vec<EpisodeResult>,
    /// Environment steps per second, policy included.
    pub steps_per_second: f64,
    /// Mean seconds per policy decision.
    pub seconds_per_action: f64,
}

/// Where and how to log rollouts.
pub struct McapOptions<'a> {
    /// The folder that receives `episode-NNNN.mcap` and `index.json`.
    pub dir: &'a Path,
    /// Free-form policy description for the metadata (run folder, bundle, algorithm).
    pub policy: String,
}

/// Runs `episodes` episodes of `env_name` under `policy`.
pub fn evaluate(
    env_name: &str,
    policy: &mut dyn Policy,
    episodes: usize,
    seed: u64,
    score: Option<ScoreRef>,
    mcap: Option<McapOptions<'_>>,
) -> Result<EvalReport, String> {
    if episodes == 0 {
        return Err("episodes must be at least 1".into());
    }
    let mut env = envs::make(env_name).map_err(|e| e.to_string())?;
    let spec = env.spec().clone();
    if let Some(m) = &mcap {
        std::fs::create_dir_all(m.dir).map_err(|e| format!("{}: {e}", m.dir.display()))?;
    }
    let t0 = std::time::Instant::now();
    let mut act_seconds = 0.0;
    let mut total_steps = 0usize;
    let mut results = Vec::with_capacity(episodes);
    let mut index = Vec::new();
    for e in 0..episodes {
        let ep_seed = seed + e as u64;
        let mut obs = env.reset(ep_seed).map_err(|e| e.to_string())?;
        policy.reset(ep_seed);
        let mut writer = match &mcap {
            Some(m) => {
                let meta = BTreeMap::from([
                    ("env".to_string(), env_name.to_string()),
                    ("episode".to_string(), e.to_string()),
                    ("seed".to_string(), ep_seed.to_string()),
                    ("policy".to_string(), m.policy.clone()),
                ]);
                let path = m.dir.join(format!("episode-{e:04}.mcap"));
                let mut w = EpisodeWriter::create(&path, meta).map_err(|e| e.to_string())?;
                w.frame(0, &env.frame().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
                Some(w)
            }
            None => None,
        };
        let (mut ret, mut steps) = (0.0, 0usize);
        let terminated;
        loop {
            let o32: Vec<f32> = obs.iter().map(|v| *v as f32).collect();
            let ta = std::time::Instant::now();
            let d = policy.act(&o32);
            act_seconds += ta.elapsed().as_secs_f64();
            let action: Vec<f64> = d
                .action
                .iter()
                .zip(spec.action_space.low.iter().zip(&spec.action_space.high))
                .map(|(a, (lo, hi))| f64::from(*a).clamp(*lo, *hi))
                .collect();
            let step = env.step(&action).map_err(|e| e.to_string())?;
            ret += step.reward;
            if let Some(w) = writer.as_mut() {
                w.step(&StepRecord {
                    t: steps,
                    observation: obs.clone(),
                    action: action.clone(),
                    reward: step.reward,
                    q: d.q.map(f64::from),
                    rtg: d.rtg,
                    terminated: step.terminated,
                    truncated: step.truncated,
                })
                .map_err(|e| e.to_string())?;
                w.frame(steps + 1, &env.frame().map_err(|e| e.to_string())?).map_err(|e| e.to_string())?;
            }
            steps += 1;
            obs = step.obs;
            if step.terminated || step.truncated || steps >= spec.max_episode_steps {
                terminated = step.terminated;
                break;
            }
        }
        total_steps += steps;
        let file = match writer {
            Some(w) => {
                let p = w.finish().map_err(|e| e.to_string())?;
                let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
                index.push(IndexEntry {
                    episode: e,
                    file: name.clone(),
                    seed: ep_seed,
                    r#return: ret,
                    steps,
                });
                Some(name)
            }
            None => None,
        };
        results.push(EpisodeResult {
            episode: e,
            seed: ep_seed,
            r#return: ret,
            steps,
            terminated,
            normalized_score: score.map(|s| s.normalize(ret)),
            mcap: file,
        });
    }
    if let Some(m) = &mcap {
        let meta =
            serde_json::json!({ "env": env_name, "seed": seed, "episodes": episodes, "policy": m.policy });
        rollouts::write_index(m.dir, &meta, &index).map_err(|e| e.to_string())?;
    }
    let returns: Vec<f64> = results.iter().map(|r| r.r#return).collect();
    let (return_mean, return_std) = mean_std(&returns);
    let norm: Option<Vec<f64>> = results.iter().map(|r| r.normalized_score).collect();
    let elapsed = t0.elapsed().as_secs_f64();
    Ok(EvalReport {
        env: env_name.to_string(),
        episodes,
        seed,
        return_mean,
        return_std,
        normalized_score_mean: score.map(|s| s.normalize(return_mean)),
        normalized_score_std: norm.map(|n| mean_std(&n).1),
        results,
        steps_per_second: total_steps as f64 / elapsed.max(1e-9),
        seconds_per_action: act_seconds / total_steps.max(1) as f64,
    })
}

/// Mean and population standard deviation.
pub fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    (mean, (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt())
}

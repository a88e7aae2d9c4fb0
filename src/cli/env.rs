//! `preflab env list` and `preflab env rollout` (DESIGN.md, "Contracts").

use super::print_json;
use crate::envs::{self, ENV_NAMES};
use anyhow::{Context, bail};
use clap::Subcommand;
use std::io::Write;
use std::path::PathBuf;

/// `preflab env ...`
#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// List the built-in environments with their spaces and limits.
    List {
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Step an environment from a given state (or a seeded reset) through a list of actions,
    /// printing one JSON line per step: {"obs":[...],"reward":r,"terminated":b,"truncated":b}.
    /// Stops at the end of the episode.
    Rollout {
        /// Environment name (see `preflab env list`).
        #[arg(long)]
        env: String,
        /// Internal state to start from, comma-separated (pendulum: theta,theta_dot;
        /// mountain-car: position,velocity; point-maze: x,y,vx,vy).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, conflicts_with = "seed")]
        state: Option<Vec<f64>>,
        /// Reset with this seed instead (Gymnasium-identical for pendulum and mountain-car).
        #[arg(long)]
        seed: Option<u64>,
        /// JSON file with the actions: an array of arrays (or of numbers for 1-D actions).
        #[arg(long)]
        actions: PathBuf,
        /// Add each step's drawable frame to its line.
        #[arg(long)]
        frames: bool,
    },
}

/// Runs an `env` subcommand.
pub fn run(cmd: EnvCommand) -> anyhow::Result<()> {
    match cmd {
        EnvCommand::List { json } => list(json),
        EnvCommand::Rollout { env, state, seed, actions, frames } => {
            rollout(&env, state, seed, &actions, frames)
        }
    }
}

fn list(json: bool) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    if !json {
        writeln!(out, "{:<26} {:>4} {:>4} {:>6}  reference", "name", "obs", "act", "limit")?;
    }
    for name in ENV_NAMES {
        let env = envs::make(name)?;
        let spec = env.spec();
        if json {
            serde_json::to_writer(&mut out, spec)?;
            writeln!(out)?;
        } else {
            writeln!(
                out,
                "{:<26} {:>4} {:>4} {:>6}  {}",
                spec.name,
                spec.observation_space.dim(),
                spec.action_space.dim(),
                spec.max_episode_steps,
                spec.reference
            )?;
        }
    }
    Ok(())
}

/// Reads an actions file: `[[a0, a1], ...]`, or `[a, ...]` for one-dimensional actions.
fn read_actions(path: &PathBuf, act_dim: usize) -> anyhow::Result<Vec<Vec<f64>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("actions file {}", path.display()))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("actions file {}: not valid JSON", path.display()))?;
    let Some(items) = value.as_array() else {
        bail!("actions file {}: expected a JSON array of actions", path.display());
    };
    items
        .iter()
        .enumerate()
        .map(|(i, item)| {
            let nums: Option<Vec<f64>> = match item {
                serde_json::Value::Number(n) if act_dim == 1 => n.as_f64().map(|v| vec![v]),
                serde_json::Value::Array(a) => a.iter().map(serde_json::Value::as_f64).collect(),
                _ => None,
            };
            nums.with_context(|| {
                format!("actions file {}: action {i} is not an array of {act_dim} numbers", path.display())
            })
        })
        .collect()
}

#[derive(serde::Serialize)]
struct StepLine<'a> {
    obs: &'a [f64],
    reward: f64,
    terminated: bool,
    truncated: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    frame: Option<envs::Frame>,
}

fn rollout(
    name: &str,
    state: Option<Vec<f64>>,
    seed: Option<u64>,
    actions: &PathBuf,
    frames: bool,
) -> anyhow::Result<()> {
    let mut env = envs::make(name)?;
    let spec = env.spec().clone();
    let actions = read_actions(actions, spec.action_space.dim())?;
    match (state, seed) {
        (Some(s), _) => {
            env.reset_to(&s)?;
        }
        (None, Some(seed)) => {
            env.reset(seed)?;
        }
        (None, None) => bail!("give the start as --state {} or --seed S", spec.state_names.join(",")),
    }
    for (i, a) in actions.iter().enumerate() {
        envs::check_action(&spec, i, a)?;
    }
    for (i, a) in actions.iter().enumerate() {
        let step = env.step(a)?;
        let frame = if frames { Some(env.frame()?) } else { None };
        print_json(&StepLine {
            obs: &step.obs,
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            frame,
        })?;
        if step.terminated || step.truncated {
            if i + 1 < actions.len() {
                tracing::warn!(
                    "episode ended after {} steps; {} actions left unused",
                    i + 1,
                    actions.len() - i - 1
                );
            }
            break;
        }
    }
    Ok(())
}

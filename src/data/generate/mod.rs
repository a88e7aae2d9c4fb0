//! Behaviour datasets for the built-in environments, in the spirit of D4RL: a scripted expert
//! controller per environment, degraded by ε-random actions and Gaussian noise into `medium`,
//! mixed over time into `medium-replay`, concatenated with `expert` into `medium-expert`.
//!
//! Controllers:
//! - pendulum: energy pumping (dE/dt = 3uθ̇ for E = θ̇²/2 + 15 cos θ) to the upright energy,
//!   then a PD catch near the top;
//! - mountain-car: push along the velocity (pumps energy every swing);
//! - point mazes: D4RL's waypoint scheme: BFS over the maze graph to a target cell, PD control
//!   (p = 10, d = −1, as `waypoint_controller.py`) toward the next cell on the path. `expert`
//!   heads for the goal; `medium` visits random goal cells one after another (D4RL's maze2d
//!   data), heading for the true goal only part of the time, so that good trajectories have to
//!   be stitched from pieces. `waypoints` is D4RL's `maze2d-*-v1` generation itself (its
//!   `WaypointController` and `generate_maze2d_datasets.py --noisy`, rewards relabeled from
//!   the position before each step): one continuous run, never reset, between jittered
//!   targets drawn over every open cell, each leg an episode; few legs aim at the goal, so
//!   reaching it mostly needs pieces of several.
//! - `gym:Hopper-*`: a linear policy on normalized observations, found by Augmented Random
//!   Search (`scripts/ars_linear.py`, which prints these weights): a = clip(M (s − μ) / σ, ±1).
//!
//! Other Gymnasium environments have no controller: only `random` generates their data.

/// Revision of the generator's shared code (episode layout, noise, mixing), for the results'
/// records; each behaviour has its own as well ([`PolicyKind::revision`]).
pub const REVISION: u32 = 1;

mod collect;
mod hopper;
mod waypoints;

use collect::Collector;
use hopper::{HOPPER_LINEAR, HOPPER_M, HOPPER_MU, LinearPolicy};
use waypoints::Waypoints;

use super::{Dataset, Error, Matrix, MetaValue, Result, SourceFormat};
use crate::envs::{self, Env, MazeLayout, PointMaze, RewardKind};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// The behaviour-policy families of `preflab dataset generate --policy`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// Uniform random actions.
    Random,
    /// The degraded controller (normalized score roughly 30-50).
    Medium,
    /// The scripted controller with small action noise.
    Expert,
    /// Episodes whose skill grows from random to medium over the dataset, like a replay buffer.
    MediumReplay,
    /// Half medium rows, then half expert rows, as D4RL's stitched medium-expert files.
    MediumExpert,
    /// Mazes only: legs between random non-goal cells in one continuous run (D4RL maze2d).
    Waypoints,
}

impl std::str::FromStr for PolicyKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        PolicyKind::ALL.into_iter().find(|p| p.name() == s).ok_or_else(|| {
            let names: Vec<_> = PolicyKind::ALL.iter().map(|p| p.name()).collect();
            format!("unknown policy {s:?}; one of {}", names.join(", "))
        })
    }
}

impl PolicyKind {
    /// Every family, in order of quality.
    pub const ALL: [PolicyKind; 6] = [
        PolicyKind::Random,
        PolicyKind::MediumReplay,
        PolicyKind::Medium,
        PolicyKind::MediumExpert,
        PolicyKind::Expert,
        PolicyKind::Waypoints,
    ];

    /// The name on the command line and in file metadata.
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Random => "random",
            PolicyKind::Medium => "medium",
            PolicyKind::Expert => "expert",
            PolicyKind::MediumReplay => "medium-replay",
            PolicyKind::MediumExpert => "medium-expert",
            PolicyKind::Waypoints => "waypoints",
        }
    }

    /// The revision of this family's generator, raised whenever what it generates changes, so
    /// that results made from the old data are not taken for the new data's (`bench paper`
    /// hashes it; `tests/generate_quality.rs` pins each revision's output). 2 for `waypoints`:
    /// D4RL's own controller and target draw (revision 1 drove preflab's PD between cells,
    /// never to the goal).
    pub fn revision(self) -> u32 {
        match self {
            PolicyKind::Waypoints => 2,
            _ => 1,
        }
    }
}

/// How good one episode's behaviour is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Skill {
    /// Probability of a uniform random action at each step.
    pub epsilon: f64,
    /// Std of Gaussian action noise, as a fraction of the action half-range.
    pub noise: f64,
    /// Mazes: probability that a new waypoint target is the true goal (else a random cell).
    pub goal_prob: f64,
    /// Scale of the controller's action (a weaker push than the expert's when below 1).
    pub gain: f64,
}

impl Skill {
    /// Uniform random actions.
    pub const RANDOM: Skill = Skill { epsilon: 1.0, noise: 0.0, goal_prob: 0.0, gain: 1.0 };
    /// The controller with a little noise (D4RL's experts are stochastic policies too).
    pub const EXPERT: Skill = Skill { epsilon: 0.0, noise: 0.1, goal_prob: 1.0, gain: 1.0 };

    /// The `medium` skill of an environment, tuned so its normalized score lands in 30-50
    /// (measured over 100 episodes: pendulum 41, mountain-car 37, mazes 30-48; since the wall
    /// rule's corner fix the medium maze 51.4 and the large one 29.7: the test
    /// `medium_scores_between_25_and_55` keeps them near). Mountain car needs a weak push
    /// (gain 0.12): ε-random actions barely slow the pumping controller, while a weak one
    /// fails to reach the flag in about half the episodes.
    pub fn medium(env: &str) -> Skill {
        match env {
            "pendulum" => Skill { epsilon: 0.7, noise: 0.5, goal_prob: 1.0, gain: 1.0 },
            "mountain-car" => Skill { epsilon: 0.3, noise: 0.5, goal_prob: 1.0, gain: 0.12 },
            // The ARS policy scores 96 alone, 82 at the expert's noise; this gives 39 (Python,
            // 20 episodes), D4RL's hopper-medium is 44.
            e if e.starts_with("gym:Hopper-") => {
                Skill { epsilon: 0.05, noise: 0.2, goal_prob: 0.0, gain: 1.0 }
            }
            _ => Skill { epsilon: 0.1, noise: 0.3, goal_prob: 0.2, gain: 1.0 },
        }
    }

    /// Linear interpolation from `a` (t = 0) to `b` (t = 1).
    pub fn lerp(a: Skill, b: Skill, t: f64) -> Skill {
        let l = |x: f64, y: f64| x + (y - x) * t;
        Skill {
            epsilon: l(a.epsilon, b.epsilon),
            noise: l(a.noise, b.noise),
            goal_prob: l(a.goal_prob, b.goal_prob),
            gain: l(a.gain, b.gain),
        }
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct GenerateConfig {
    /// Built-in environment name.
    pub env: String,
    /// Behaviour family.
    pub policy: PolicyKind,
    /// Number of raw rows.
    pub steps: usize,
    /// Seed of everything random (episode resets, actions, noise).
    pub seed: u64,
}

/// A scripted controller for one environment.
enum Controller {
    Pendulum,
    MountainCar,
    Maze {
        waypoints: Box<Waypoints>,
        goal: [f64; 2],
        target: [f64; 2],
    },
    /// A linear policy on normalized observations (Gymnasium's Hopper).
    Linear(&'static LinearPolicy),
    /// No controller (other Gymnasium environments): only uniform random actions.
    None {
        act_dim: usize,
    },
}

impl Controller {
    fn for_env(env: &dyn Env) -> Result<Controller> {
        let name = env.spec().name.as_str();
        Ok(match name {
            "pendulum" => Controller::Pendulum,
            "mountain-car" => Controller::MountainCar,
            n if n.starts_with("point-maze-") => {
                let layout = match n.trim_end_matches("-dense") {
                    "point-maze-umaze" => MazeLayout::UMaze,
                    "point-maze-medium" => MazeLayout::Medium,
                    _ => MazeLayout::Large,
                };
                let goal = PointMaze::new(layout, RewardKind::Sparse).target();
                Controller::Maze { waypoints: Box::new(Waypoints::new(layout)), goal, target: goal }
            }
            n if n.starts_with("gym:Hopper-") => {
                let spec = env.spec();
                let (obs, act) = (spec.observation_space.dim(), spec.action_space.dim());
                if (obs, act) != (HOPPER_MU.len(), HOPPER_M.len()) {
                    return Err(Error::Config(format!(
                        "{n}: the hopper controller takes Gymnasium's default {}-value observation and {} actions, \
                         not {obs} and {act}",
                        HOPPER_MU.len(),
                        HOPPER_M.len()
                    )));
                }
                Controller::Linear(&HOPPER_LINEAR)
            }
            n if n.starts_with(envs::gym::PREFIX) => {
                Controller::None { act_dim: env.spec().action_space.dim() }
            }
            other => return Err(Error::Config(format!("no scripted controller for environment {other:?}"))),
        })
    }

    /// Picks a waypoint target for the maze: the goal with probability `goal_prob`.
    fn new_target(&mut self, rng: &mut ChaCha8Rng, goal_prob: f64) {
        if let Controller::Maze { waypoints, goal, target } = self {
            *target = if rng.random::<f64>() < goal_prob {
                *goal
            } else {
                let cells = waypoints.layout.open_cells();
                let (w, h) = cells[rng.random_range(0..cells.len())];
                [w as f64, h as f64]
            };
        }
    }

    /// The behaviour's current waypoint target (mazes), for `infos/goal`.
    fn target(&self) -> Option<[f64; 2]> {
        match self {
            Controller::Maze { target, .. } => Some(*target),
            _ => None,
        }
    }

    /// The noiseless controller action.
    fn act(&mut self, obs: &[f64], rng: &mut ChaCha8Rng, goal_prob: f64) -> Vec<f64> {
        // A maze behaviour that reached a waypoint target other than the goal picks the next.
        if let Controller::Maze { goal, target, .. } = self
            && target != goal
            && (obs[0] - target[0]).hypot(obs[1] - target[1]) < 0.2
        {
            self.new_target(rng, goal_prob);
        }
        match self {
            Controller::Pendulum => {
                let th = obs[1].atan2(obs[0]);
                let thdot = obs[2];
                // Upright energy E = θ̇²/2 + 15 cos θ = 15 (θ̈ = 15 sin θ + 3u).
                let energy = 0.5 * thdot * thdot + 15.0 * th.cos();
                let u = if th.cos() > 0.85 {
                    -(10.0 * th + 2.0 * thdot)
                } else {
                    2.0 * (thdot * (15.0 - energy)).signum()
                };
                vec![u.clamp(-2.0, 2.0)]
            }
            Controller::MountainCar => vec![if obs[1] >= 0.0 { 1.0 } else { -1.0 }],
            Controller::Maze { waypoints, target, .. } => {
                let pos = [obs[0], obs[1]];
                let aim = waypoints.aim(pos, *target);
                (0..2).map(|i| (10.0 * (aim[i] - pos[i]) - obs[2 + i]).clamp(-1.0, 1.0)).collect()
            }
            Controller::Linear(p) => p.act(obs),
            Controller::None { act_dim } => vec![0.0; *act_dim],
        }
    }
}

/// Generates a behaviour dataset; `progress` receives the number of rows done so far.
pub fn generate(cfg: &GenerateConfig, progress: &mut dyn FnMut(usize)) -> Result<Dataset> {
    if cfg.steps == 0 {
        return Err(Error::Config("--steps must be at least 1".into()));
    }
    let mut c = Collector::new(&cfg.env, cfg.seed)?;
    if matches!(c.controller, Controller::None { .. }) && cfg.policy != PolicyKind::Random {
        return Err(Error::Config(format!(
            "{} has no scripted controller in preflab: only --policy random generates its data",
            cfg.env
        )));
    }
    let medium = Skill::medium(&cfg.env);
    let mut done = 0;
    if cfg.policy == PolicyKind::Waypoints {
        if !matches!(c.controller, Controller::Maze { .. }) {
            return Err(Error::Config(format!(
                "policy waypoints drives between maze cells: {} is not a maze",
                cfg.env
            )));
        }
        c.waypoint_run(cfg.steps, progress)?;
        done = cfg.steps;
    }
    while done < cfg.steps {
        let frac = done as f64 / cfg.steps as f64;
        let skill = match cfg.policy {
            PolicyKind::Random => Skill::RANDOM,
            PolicyKind::Medium => medium,
            PolicyKind::Expert => Skill::EXPERT,
            PolicyKind::MediumReplay => Skill::lerp(Skill::RANDOM, medium, frac),
            PolicyKind::MediumExpert if frac < 0.5 => medium,
            PolicyKind::MediumExpert => Skill::EXPERT,
            PolicyKind::Waypoints => unreachable!("generated above"),
        };
        let cap = if cfg.policy == PolicyKind::MediumExpert && frac < 0.5 {
            cfg.steps / 2 - done
        } else {
            cfg.steps - done
        };
        done += c.episode(skill, cap.max(1))?;
        progress(done);
    }
    let spec = c.env.spec().clone();
    let r = c.rows;
    let obs_dim = spec.observation_space.dim();
    let n = r.term.len();
    let mut infos = BTreeMap::new();
    if !r.goal.is_empty() {
        infos.insert("goal".to_string(), Matrix::new(2, r.goal));
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("env".into(), MetaValue::Text(cfg.env.clone()));
    metadata.insert("policy".into(), MetaValue::Text(cfg.policy.name().into()));
    metadata.insert("algorithm".into(), MetaValue::Text("scripted".into()));
    let seed = i64::try_from(cfg.seed).map_or_else(|_| MetaValue::Text(cfg.seed.to_string()), MetaValue::Int);
    metadata.insert("seed".into(), seed);
    metadata.insert("generator".into(), MetaValue::Text(format!("preflab {}", env!("CARGO_PKG_VERSION"))));
    let qcols = r.qpos.len() / n;
    let vcols = r.qvel.len() / n;
    Ok(Dataset {
        observations: Matrix::new(obs_dim, r.obs),
        actions: Matrix::new(spec.action_space.dim(), r.act),
        next_observations: Some(Matrix::new(obs_dim, r.next)),
        rewards: Some(r.rew),
        terminals: r.term,
        timeouts: r.timeout,
        qpos: (qcols > 0).then(|| Matrix::new(qcols, r.qpos)),
        qvel: (vcols > 0).then(|| Matrix::new(vcols, r.qvel)),
        infos,
        metadata,
        source: SourceFormat::Memory,
        task: Some(cfg.env.clone()),
    })
}

/// Returns of `episodes` full episodes at `skill` (for reference scores and tuning).
pub fn episode_returns(env: &str, skill: Skill, episodes: usize, seed: u64) -> Result<Vec<f64>> {
    let mut c = Collector::new(env, seed)?;
    for _ in 0..episodes {
        c.episode(skill, usize::MAX)?;
    }
    Ok(c.rows.returns)
}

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

use super::{Dataset, Error, Matrix, MetaValue, Result, SourceFormat};
use crate::envs::{self, Env, MazeLayout, PointMaze, RewardKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::{BTreeMap, VecDeque};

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
    /// (measured over 100 episodes: pendulum 41, mountain-car 37, mazes 30-48; the test
    /// `medium_scores_between_30_and_50` keeps them there). Mountain car needs a weak push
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

/// `a = clip(M (s − μ) / σ, −1, 1)`: ARS's linear policy (Mania et al. 2018, V2-t).
pub struct LinearPolicy {
    mu: &'static [f64],
    sd: &'static [f64],
    m: &'static [&'static [f64]],
}

impl LinearPolicy {
    fn act(&self, obs: &[f64]) -> Vec<f64> {
        self.m
            .iter()
            .map(|row| {
                let z: f64 = row
                    .iter()
                    .zip(obs)
                    .zip(self.mu.iter().zip(self.sd))
                    .map(|((w, s), (m, d))| w * (s - m) / d)
                    .sum();
                z.clamp(-1.0, 1.0)
            })
            .collect()
    }
}

/// Hopper-v4, ARS V2-t (`python scripts/ars_linear.py --env Hopper-v4 --iters 150 --seed 0`).
static HOPPER_LINEAR: LinearPolicy =
    LinearPolicy { mu: &HOPPER_MU, sd: &HOPPER_SD, m: &[&HOPPER_M[0], &HOPPER_M[1], &HOPPER_M[2]] };
const HOPPER_MU: [f64; 11] = [
    1.277298e+00,
    -7.272987e-02,
    -3.833353e-01,
    -3.165545e-01,
    2.236748e-01,
    1.875132e+00,
    -1.092455e-01,
    -1.112792e-02,
    -2.727759e-01,
    -1.386232e-01,
    -5.224773e-01,
];
const HOPPER_SD: [f64; 11] = [
    1.734136e-01,
    5.690622e-02,
    2.725558e-01,
    2.426674e-01,
    6.241391e-01,
    7.780718e-01,
    1.343813e+00,
    7.363790e-01,
    1.693879e+00,
    2.241313e+00,
    5.510256e+00,
];
const HOPPER_M: [[f64; 11]; 3] = [
    [
        -5.480124e-02,
        -3.332197e-01,
        -7.423314e-03,
        -1.846081e-02,
        -2.561772e-01,
        -1.566719e-02,
        8.927163e-02,
        -1.955131e-01,
        -4.307128e-02,
        -1.137435e-01,
        7.200848e-02,
    ],
    [
        -1.372698e-01,
        1.239161e-02,
        1.920641e-01,
        -1.352200e-01,
        -1.203468e-01,
        -1.551462e-01,
        -1.109224e-01,
        1.232480e-01,
        1.491238e-01,
        -1.751164e-01,
        -1.624469e-01,
    ],
    [
        3.587330e-01,
        3.757134e-02,
        2.926613e-01,
        4.865790e-02,
        1.261747e-02,
        -3.294799e-01,
        -1.781082e-02,
        -3.251505e-02,
        4.740446e-02,
        -1.630024e-01,
        3.005989e-01,
    ],
];

/// Shortest-path next hops between all cells of a maze, computed once per controller (one
/// BFS per target cell), so a step costs a table lookup.
struct Waypoints {
    layout: MazeLayout,
    cols: usize,
    /// `next[to * n + from]`: the neighbour of `from` one step closer to `to`.
    next: Vec<Option<(i64, i64)>>,
}

impl Waypoints {
    fn new(layout: MazeLayout) -> Self {
        let (rows, cols) = layout.size();
        let n = rows * cols;
        let idx = |(w, h): (i64, i64)| w as usize * cols + h as usize;
        let mut next = vec![None; n * n];
        const STEPS: [(i64, i64); 4] = [(1, 0), (-1, 0), (0, 1), (0, -1)];
        let open = layout.open_cells();
        for &to in &open {
            let mut dist = vec![usize::MAX; n];
            let mut queue = VecDeque::from([to]);
            dist[idx(to)] = 0;
            while let Some((w, h)) = queue.pop_front() {
                for (dw, dh) in STEPS {
                    let nb = (w + dw, h + dh);
                    if !layout.is_wall(nb.0, nb.1) && dist[idx(nb)] == usize::MAX {
                        dist[idx(nb)] = dist[idx((w, h))] + 1;
                        queue.push_back(nb);
                    }
                }
            }
            // Ties between equally short paths go to the first neighbour in STEPS order.
            for &(w, h) in &open {
                let d = dist[idx((w, h))];
                if d == 0 || d == usize::MAX {
                    continue;
                }
                next[idx(to) * n + idx((w, h))] = STEPS
                    .iter()
                    .map(|(dw, dh)| (w + dw, h + dh))
                    .find(|nb| !layout.is_wall(nb.0, nb.1) && dist[idx(*nb)] + 1 == d);
            }
        }
        Waypoints { layout, cols, next }
    }

    /// The neighbour of `from` one step closer to `to` on a shortest path (`None` when either is
    /// a wall, or `from == to`).
    fn next_cell(&self, from: (i64, i64), to: (i64, i64)) -> Option<(i64, i64)> {
        let (rows, cols) = self.layout.size();
        let inside = |(w, h): (i64, i64)| (0..rows as i64).contains(&w) && (0..cols as i64).contains(&h);
        if !inside(from) || !inside(to) {
            return None;
        }
        let idx = |(w, h): (i64, i64)| w as usize * self.cols + h as usize;
        self.next[idx(to) * (rows * cols) + idx(from)]
    }

    /// The point to steer at: the next cell on a shortest path to `target`'s cell, or `target`
    /// itself once in its cell.
    fn aim(&self, pos: [f64; 2], target: [f64; 2]) -> [f64; 2] {
        let from = MazeLayout::cell_of(pos[0], pos[1]);
        let to = MazeLayout::cell_of(target[0], target[1]);
        if from == to || self.layout.is_wall(from.0, from.1) || self.layout.is_wall(to.0, to.1) {
            return target;
        }
        let idx = |(w, h): (i64, i64)| w as usize * self.cols + h as usize;
        let n = self.next.len().isqrt();
        match self.next[idx(to) * n + idx(from)] {
            Some((w, h)) => [w as f64, h as f64],
            None => target,
        }
    }
}

/// Rolls out behaviour episodes and collects rows.
struct Collector {
    env: Box<dyn Env>,
    controller: Controller,
    rng: ChaCha8Rng,
    rows: Rows,
}

#[derive(Default)]
struct Rows {
    obs: Vec<f32>,
    next: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    term: Vec<bool>,
    timeout: Vec<bool>,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    goal: Vec<f32>,
    returns: Vec<f64>,
}

impl Rows {
    /// One transition: the observation and action, the step's next observation and reward,
    /// the state before the step, and the behaviour's waypoint target (mazes).
    fn record(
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
    fn new(env: &str, seed: u64) -> Result<Collector> {
        let env = envs::make(env)?;
        let controller = Controller::for_env(env.as_ref())?;
        Ok(Collector { env, controller, rng: ChaCha8Rng::seed_from_u64(seed), rows: Rows::default() })
    }

    /// Runs one episode at `skill`, stopping early after `max_rows` rows (then the last row is
    /// marked as a timeout: the data ends there).
    fn episode(&mut self, skill: Skill, max_rows: usize) -> Result<usize> {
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

/// D4RL's `WaypointController` (`d4rl/pointmaze/waypoint_controller.py`, p = 10, d = −1,
/// thresholds 0.1), which made the `maze2d-*-v1` files.
///
/// A new target cell (the target rounded, as `gridify_state`) gets a plan: the cells of a
/// shortest path from the ball's cell, each intermediate one offset by −U(0, 0.2) per axis,
/// the last the target cell's centre. The controller steers at the current waypoint and moves
/// to the next only when within 0.1 of it and slow (the position moved under 0.1 since the last
/// call); the leg is solved within 0.1 of the target cell's centre, slow.
struct D4rlWaypoints {
    /// `_target`: the cell of the current target.
    target: Option<(i64, i64)>,
    plan: Vec<[f64; 2]>,
    next: usize,
    /// `_waypoint_prev_loc`: the position at the last call (the start *cell* after a new plan,
    /// as D4RL sets it).
    prev: [f64; 2],
}

/// `(int(round(x)), int(round(y)))`: Python rounds half to even.
fn gridify(p: [f64; 2]) -> (i64, i64) {
    (p[0].round_ties_even() as i64, p[1].round_ties_even() as i64)
}

impl D4rlWaypoints {
    fn new() -> Self {
        D4rlWaypoints { target: None, plan: Vec::new(), next: 0, prev: [0.0; 2] }
    }

    /// `_new_target`: the plan from `start` to `target`'s cell. D4RL walks q-iteration's argmax
    /// (at most 100 steps); a BFS next-cell table gives the same shortest paths.
    fn plan(&mut self, paths: &Waypoints, start: [f64; 2], target: (i64, i64), rng: &mut ChaCha8Rng) {
        let from = gridify(start);
        let mut plan = Vec::new();
        let mut cell = from;
        for _ in 0..100 {
            let step = if cell == target { Some(target) } else { paths.next_cell(cell, target) };
            let Some(step) = step else { break };
            let mut p = [step.0 as f64, step.1 as f64];
            if step != target {
                p[0] -= rng.random::<f64>() * 0.2;
                p[1] -= rng.random::<f64>() * 0.2;
            }
            plan.push(p);
            cell = step;
            if step == target {
                break;
            }
        }
        if plan.last() != Some(&[target.0 as f64, target.1 as f64]) {
            // No path (cannot happen on the built-in maps): steer at the target itself.
            plan.push([target.0 as f64, target.1 as f64]);
        }
        *self = D4rlWaypoints { target: Some(target), plan, next: 0, prev: [from.0 as f64, from.1 as f64] };
    }

    /// `get_action`: the action (before noise) and whether the leg is solved.
    fn act(
        &mut self,
        paths: &Waypoints,
        pos: [f64; 2],
        vel: [f64; 2],
        target: [f64; 2],
        rng: &mut ChaCha8Rng,
    ) -> ([f64; 2], bool) {
        let cell = gridify(target);
        if self.target != Some(cell) {
            self.plan(paths, pos, cell, rng);
        }
        let centre = [cell.0 as f64, cell.1 as f64];
        let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
        let moved = dist(self.prev, pos);
        let solved = dist(pos, centre) < 0.1 && moved < 0.1;
        let aim = if solved { centre } else { self.plan[self.next] };
        let a = [0, 1].map(|i| (10.0 * (aim[i] - pos[i]) - vel[i]).clamp(-1.0, 1.0));
        if !solved && dist(pos, aim) < 0.1 && moved < 0.1 && self.next + 1 < self.plan.len() {
            self.next += 1;
        }
        self.prev = pos;
        (a, solved)
    }
}

impl Collector {
    /// D4RL's `generate_maze2d_datasets.py --noisy`: one run, never reset, between targets
    /// drawn over every open cell (the goal's included) and jittered by U(−0.1, 0.1); actions
    /// get N(0, 0.5²) noise; a leg ends when solved or after the step limit, and its last row
    /// is marked as a timeout. Rewards are D4RL's relabeling (`relabel_maze2d_rewards.py`):
    /// the reward of the row's own position, before its step.
    ///
    /// Where preflab differs: D4RL keeps the observation before the last step as the next
    /// leg's first (its loop skips `s = ns` when a leg ends); here the next leg starts from the
    /// ball's state, so that rows chain. Leg ends are timeouts rather than terminals, as the
    /// task's goal is not where a leg ends.
    fn waypoint_run(&mut self, steps: usize, progress: &mut dyn FnMut(usize)) -> Result<()> {
        let Controller::Maze { waypoints, .. } = &self.controller else {
            unreachable!("checked by generate")
        };
        let paths = waypoints.as_ref();
        let name = self.env.spec().name.clone();
        let maze = PointMaze::new(
            paths.layout,
            if name.ends_with("-dense") { RewardKind::Dense } else { RewardKind::Sparse },
        );
        let limit = self.env.spec().max_episode_steps;
        let cells = paths.layout.open_cells();
        let mut ctrl = D4rlWaypoints::new();
        let seed = self.rng.random::<u64>();
        let mut obs = self.env.reset(seed)?;
        let (mut done, mut ts, mut ret) = (0, 0, 0.0);
        let mut target = [0.0; 2];
        let new_target = |rng: &mut ChaCha8Rng, target: &mut [f64; 2]| {
            let (w, h) = cells[rng.random_range(0..cells.len())];
            *target = [w as f64 + rng.random_range(-0.1..0.1), h as f64 + rng.random_range(-0.1..0.1)];
        };
        new_target(&mut self.rng, &mut target);
        while done < steps {
            if ts == 0 {
                // A fresh step count for the leg; the ball stays where it is.
                obs = self.env.reset_to(&obs)?;
            }
            let (pos, vel) = ([obs[0], obs[1]], [obs[2], obs[3]]);
            let (mut a, solved) = ctrl.act(paths, pos, vel, target, &mut self.rng);
            for ai in a.iter_mut() {
                let z: f64 = self.rng.sample(StandardNormal);
                *ai = f64::from((*ai + 0.5 * z).clamp(-1.0, 1.0) as f32);
            }
            let leg_over = solved || ts >= limit || done + 1 == steps;
            let (qpos, qvel) = self.env.qpos_qvel();
            let mut step = self.env.step(&a)?;
            step.reward = maze.reward_at(pos[0], pos[1]);
            self.rows.record(&obs, &a, &step, &qpos, &qvel, Some(target));
            ret += step.reward;
            self.rows.term.push(false);
            self.rows.timeout.push(leg_over);
            done += 1;
            ts += 1;
            obs = step.obs;
            if leg_over {
                self.rows.returns.push(ret);
                (ts, ret) = (0, 0.0);
                new_target(&mut self.rng, &mut target);
                progress(done);
            }
        }
        Ok(())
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

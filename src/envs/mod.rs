//! Built-in environments, pure Rust, behind one [`Env`] trait.
//!
//! Each is a port of a reference implementation and is checked step by step against traces
//! that `scripts/golden_traces.py` records from that reference (`tests/envs_golden.rs`):
//! - `pendulum`: Gymnasium `Pendulum-v1`, exact (float32 observations, float64 state).
//! - `mountain-car`: Gymnasium `MountainCarContinuous-v0`, exact, including NumPy's mixed
//!   float32/float64 arithmetic.
//! - `point-maze-{umaze,medium,large}[-dense]`: D4RL's maze2d point mass, exact in free space
//!   (MuJoCo's Euler step with implicit damping in closed form) and with a deterministic wall
//!   rule of its own where MuJoCo's soft contacts are solver-dependent.
//!
//! Any Gymnasium MuJoCo environment runs through a Python worker as `gym:<id>`
//! (`gym:Hopper-v4`; [`gym`]), drawn from its geoms ([`gym::Drawing`]).
//!
//! Actions are float32 values, as in Gymnasium's `Box(dtype=float32)` action spaces: `step`
//! rounds each component to f32 before using it.

mod frame;
pub mod gym;
mod mountain_car;
pub mod np_random;
mod pendulum;
pub mod plane;
mod point_maze;
mod vec_env;

pub use frame::{Color, Frame, Shape};
pub use mountain_car::MountainCar;
pub use pendulum::Pendulum;
pub use point_maze::{MazeLayout, PointMaze, RewardKind};
pub use vec_env::{MAX_ENVS, VecEnv};

use serde::Serialize;

/// Errors of the environment layer.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No built-in environment has this name.
    #[error("unknown environment {name:?}; built-in environments: {known}")]
    UnknownEnv {
        /// The name asked for.
        name: String,
        /// Comma-separated list of valid names.
        known: String,
    },
    /// A state vector of the wrong length or with non-finite values.
    #[error("environment {env}: {problem}")]
    BadState {
        /// Environment name.
        env: String,
        /// What is wrong with the state.
        problem: String,
    },
    /// A Gymnasium environment could not start or its worker failed.
    #[error("{env}: {problem}")]
    Gym {
        /// `gym:<id>`.
        env: String,
        /// What went wrong, and what to do about it where that is known.
        problem: String,
    },
    /// An action vector of the wrong length or with non-finite values.
    #[error("environment {env}: action {index}: {problem}")]
    BadAction {
        /// Environment name.
        env: String,
        /// Index of the action in the sequence (0-based).
        index: usize,
        /// What is wrong with it.
        problem: String,
    },
}

/// Result type of the environment layer.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A box-shaped space `[low, high]` per dimension.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BoxSpace {
    /// Lower bounds, one per dimension.
    pub low: Vec<f64>,
    /// Upper bounds, one per dimension.
    pub high: Vec<f64>,
}

impl BoxSpace {
    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.low.len()
    }
}

/// Static description of an environment.
#[derive(Debug, Clone, Serialize)]
pub struct EnvSpec {
    /// preflab's name (`pendulum`, `point-maze-umaze`, ...).
    pub name: String,
    /// The reference implementation this env ports.
    pub reference: String,
    /// Observation space.
    pub observation_space: BoxSpace,
    /// Action space.
    pub action_space: BoxSpace,
    /// Steps after which an episode is truncated (Gymnasium's `max_episode_steps`).
    pub max_episode_steps: usize,
    /// Names of the internal state components accepted by [`Env::reset_to`].
    pub state_names: Vec<String>,
}

/// The outcome of one step.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Step {
    /// Observation after the step.
    pub obs: Vec<f64>,
    /// Reward of the step.
    pub reward: f64,
    /// The episode ended by the environment's own rule (goal reached).
    pub terminated: bool,
    /// The episode ended by the step limit.
    pub truncated: bool,
}

/// A simulated environment with a Gymnasium-like interface.
pub trait Env: Send {
    /// Name, spaces, limits.
    fn spec(&self) -> &EnvSpec;
    /// Resets to a random initial state drawn from `seed`; returns the observation.
    fn reset(&mut self, seed: u64) -> Result<Vec<f64>>;
    /// Resets to a given internal state (see [`EnvSpec::state_names`]); returns the observation.
    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>>;
    /// The current internal state.
    fn state(&self) -> Vec<f64>;
    /// Advances one step. `action` must have the action space's dimension.
    fn step(&mut self, action: &[f64]) -> Result<Step>;
    /// A drawable picture of the current state, for the browser.
    fn frame(&mut self) -> Result<Frame>;
    /// Pictures of several internal states (the rows of a segment); leaves the environment in
    /// the last. A worker-backed environment answers them in one round trip.
    fn frames_of(&mut self, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        states
            .iter()
            .map(|s| {
                self.reset_to(s)?;
                self.frame()
            })
            .collect()
    }
    /// MuJoCo-style `(qpos, qvel)` of the current state: positions and velocities (pendulum:
    /// θ and θ̇; mountain car: position and velocity), stored as `infos/qpos`/`infos/qvel`.
    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>);
}

/// Names of all built-in environments, in display order.
pub const ENV_NAMES: [&str; 8] = [
    "pendulum",
    "mountain-car",
    "point-maze-umaze",
    "point-maze-medium",
    "point-maze-large",
    "point-maze-umaze-dense",
    "point-maze-medium-dense",
    "point-maze-large-dense",
];

/// Builds an environment by name: a built-in one, or `gym:<id>` through a Python worker.
pub fn make(name: &str) -> Result<Box<dyn Env>> {
    if let Some(id) = name.strip_prefix(gym::PREFIX) {
        let env = gym::GymEnv::spawn(id)?;
        remember_spec(env.spec());
        return Ok(Box::new(env));
    }
    let maze = |layout, reward| Box::new(PointMaze::new(layout, reward)) as Box<dyn Env>;
    Ok(match name {
        "pendulum" => Box::new(Pendulum::new()),
        "mountain-car" => Box::new(MountainCar::new()),
        "point-maze-umaze" => maze(MazeLayout::UMaze, RewardKind::Sparse),
        "point-maze-medium" => maze(MazeLayout::Medium, RewardKind::Sparse),
        "point-maze-large" => maze(MazeLayout::Large, RewardKind::Sparse),
        "point-maze-umaze-dense" => maze(MazeLayout::UMaze, RewardKind::Dense),
        "point-maze-medium-dense" => maze(MazeLayout::Medium, RewardKind::Dense),
        "point-maze-large-dense" => maze(MazeLayout::Large, RewardKind::Dense),
        _ => {
            return Err(Error::UnknownEnv {
                name: name.to_string(),
                known: format!("{}, or gym:<Gymnasium id>", ENV_NAMES.join(", ")),
            });
        }
    })
}

/// Specs of the Gymnasium environments started so far, so that asking again starts no worker.
static GYM_SPECS: std::sync::Mutex<Vec<EnvSpec>> = std::sync::Mutex::new(Vec::new());

fn remember_spec(spec: &EnvSpec) {
    let mut all = GYM_SPECS.lock().unwrap_or_else(|p| p.into_inner());
    if !all.iter().any(|s| s.name == spec.name) {
        all.push(spec.clone());
    }
}

/// The revision of environment `name`'s dynamics, for the results' records: a built-in
/// port's own `REVISION`, or for `gym:<id>` the Gymnasium, MuJoCo and gymnasium-robotics
/// versions that `scripts/requirements.txt` pins (the worker runs what is installed; the
/// tests hold it to those pins). `None` for an unknown name.
pub fn dynamics_revision(name: &str) -> Option<String> {
    if name.starts_with(gym::PREFIX) {
        let pins: Vec<&str> = include_str!("../../scripts/requirements.txt")
            .lines()
            .map(str::trim)
            .filter(|l| ["gymnasium==", "gymnasium-robotics==", "mujoco=="].iter().any(|p| l.starts_with(p)))
            .collect();
        return Some(pins.join(","));
    }
    let rev = match name {
        "pendulum" => pendulum::REVISION,
        "mountain-car" => mountain_car::REVISION,
        n if n.starts_with("point-maze-") => point_maze::REVISION,
        _ => return None,
    };
    Some(format!("{name}@{rev}"))
}

/// The description of environment `name` (a Gymnasium one's from its first worker: later
/// calls start none).
pub fn spec_of(name: &str) -> Result<EnvSpec> {
    if name.starts_with(gym::PREFIX) {
        let known =
            GYM_SPECS.lock().unwrap_or_else(|p| p.into_inner()).iter().find(|s| s.name == name).cloned();
        if let Some(s) = known {
            return Ok(s);
        }
    }
    Ok(make(name)?.spec().clone())
}

/// Whether `name` is a built-in environment or has the form of a Gymnasium one (`gym:<id>`;
/// whether Gymnasium knows the id is learnt by starting it).
pub fn is_env_name(name: &str) -> bool {
    ENV_NAMES.contains(&name) || name.strip_prefix(gym::PREFIX).is_some_and(gym::is_valid_id)
}

/// Gymnasium environments offered beside the built-in ones (any other `gym:<id>` works too):
/// the paper's D4RL tasks (v4 for D4RL's v2 files, v5 for Minari's) and Adroit.
pub const GYM_SUGGESTIONS: [&str; 10] = [
    "gym:Hopper-v4",
    "gym:Walker2d-v4",
    "gym:HalfCheetah-v4",
    "gym:Hopper-v5",
    "gym:Walker2d-v5",
    "gym:HalfCheetah-v5",
    "gym:AdroitHandPen-v1",
    "gym:AdroitHandDoor-v1",
    "gym:AdroitHandHammer-v1",
    "gym:AdroitHandRelocate-v1",
];

/// The environment a dataset's file name or task id suggests: D4RL's `hopper_medium_replay-v2`
/// and `maze2d-large-dense-v1`, Minari's `mujoco/hopper/medium-v0` (v5 environments) and
/// `D4RL/pen/human-v2`.
pub fn suggest(name: &str) -> Option<String> {
    let n = name.to_ascii_lowercase().replace('_', "-");
    let minari = n.starts_with("mujoco/") || n.contains("/mujoco/");
    let version = if minari { "v5" } else { "v4" };
    let words: Vec<&str> = n.split(|c: char| !c.is_ascii_alphanumeric()).collect();
    let has = |w: &str| words.contains(&w);
    for (word, id) in [("halfcheetah", "HalfCheetah"), ("walker2d", "Walker2d"), ("hopper", "Hopper")] {
        if has(word) {
            return Some(format!("gym:{id}-{version}"));
        }
    }
    for (word, id) in [("pen", "Pen"), ("door", "Door"), ("hammer", "Hammer"), ("relocate", "Relocate")] {
        if has(word) {
            return Some(format!("gym:AdroitHand{id}-v1"));
        }
    }
    if has("maze2d") {
        let layout = ["umaze", "medium", "large"].into_iter().find(|l| has(l))?;
        let dense = if has("dense") { "-dense" } else { "" };
        return Some(format!("point-maze-{layout}{dense}"));
    }
    None
}

/// Checks a state vector's length and finiteness.
pub(crate) fn check_state(spec: &EnvSpec, state: &[f64]) -> Result<()> {
    let want = spec.state_names.len();
    let bad = |problem: String| Error::BadState { env: spec.name.clone(), problem };
    if state.len() != want {
        return Err(bad(format!(
            "state has {} values, expected {want} ({})",
            state.len(),
            spec.state_names.join(",")
        )));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!("state value {} ({}) is not finite", i, spec.state_names[i])));
    }
    Ok(())
}

/// Checks an action's length and finiteness; `index` is its place in a sequence.
pub fn check_action(spec: &EnvSpec, index: usize, action: &[f64]) -> Result<()> {
    let bad = |problem: String| Error::BadAction { env: spec.name.clone(), index, problem };
    if action.len() != spec.action_space.dim() {
        return Err(bad(format!("has {} values, expected {}", action.len(), spec.action_space.dim())));
    }
    if action.iter().any(|v| !v.is_finite()) {
        return Err(bad("holds a non-finite value".into()));
    }
    Ok(())
}

/// `x ** 2` as NumPy and Python's `math.pow` compute it: libm's `pow(x, 2.0)`, which is not
/// always the correctly rounded `x * x` (83 in 100,000 random doubles differ by an ulp). The
/// exponent goes through `black_box` because LLVM otherwise rewrites `pow(x, 2.0)` as `x * x`.
pub(crate) fn np_square(x: f64) -> f64 {
    x.powf(std::hint::black_box(2.0))
}

/// `u ** 2` for an `np.float32`: libm's `powf(u, 2.0)` (see [`np_square`]).
pub(crate) fn np_square_f32(u: f32) -> f32 {
    u.powf(std::hint::black_box(2.0))
}

#[cfg(test)]
mod tests {
    #[test]
    fn file_names_suggest_their_environment() {
        let s = |n: &str| super::suggest(n);
        assert_eq!(s("hopper_medium_replay-v2.hdf5").as_deref(), Some("gym:Hopper-v4"));
        assert_eq!(s("halfcheetah-medium-expert-v2").as_deref(), Some("gym:HalfCheetah-v4"));
        assert_eq!(s("mujoco/walker2d/medium-v0").as_deref(), Some("gym:Walker2d-v5"));
        assert_eq!(s("D4RL/pen/human-v2").as_deref(), Some("gym:AdroitHandPen-v1"));
        assert_eq!(s("maze2d-large-dense-v1.hdf5").as_deref(), Some("point-maze-large-dense"));
        assert_eq!(s("maze2d-umaze-v1").as_deref(), Some("point-maze-umaze"));
        assert_eq!(s("open-door-dataset.hdf5").as_deref(), Some("gym:AdroitHandDoor-v1"));
        assert_eq!(s("my-data.hdf5"), None);
        assert_eq!(s("shopper.hdf5"), None, "whole words only");
    }
}

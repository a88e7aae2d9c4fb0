//! Gymnasium `MountainCarContinuous-v0`, ported exactly (gymnasium 1.4
//! `classic_control/continuous_mountain_car.py`).
//!
//! Gymnasium keeps the state in a float32 array after every step but draws the reset state in
//! float64, and NumPy 2 (NEP 50) does `np.float32 ∘ python float` in float32. The step below
//! follows those rules: the first step after a reset runs in f64, later steps in f32, with the
//! cosine and the reward in f64 as Python's `math` module computes them. The reward uses the
//! *unclipped* action (reference/envs-data.md §6).

use super::{BoxSpace, Color, Env, EnvSpec, Frame, Shape, Step, check_state, np_random::NpRandom, np_square};

/// Revision of these dynamics, for the results' records: raise it when a step's output changes.
pub const REVISION: u32 = 1;

const MIN_POSITION: f64 = -1.2;
const MAX_POSITION: f64 = 0.6;
const MAX_SPEED: f64 = 0.07;
const GOAL_POSITION: f64 = 0.45;
const POWER: f64 = 0.0015;
const MAX_STEPS: usize = 999;

/// The continuous mountain-car task.
#[derive(Debug, Clone)]
pub struct MountainCar {
    spec: EnvSpec,
    position: f64,
    velocity: f64,
    /// True while the state holds float64 values (right after a reset), false once a step has
    /// stored it as float32.
    state_is_f64: bool,
    elapsed: usize,
}

impl Default for MountainCar {
    fn default() -> Self {
        Self::new()
    }
}

/// The hill's height at `x` (Gymnasium's `_height`).
pub fn height(x: f64) -> f64 {
    (3.0 * x).sin() * 0.45 + 0.55
}

impl MountainCar {
    /// A car at the valley floor; call [`Env::reset`] before use.
    pub fn new() -> Self {
        MountainCar {
            spec: EnvSpec {
                name: "mountain-car".into(),
                reference: "gymnasium MountainCarContinuous-v0".into(),
                observation_space: BoxSpace {
                    low: vec![MIN_POSITION, -MAX_SPEED],
                    high: vec![MAX_POSITION, MAX_SPEED],
                },
                action_space: BoxSpace { low: vec![-1.0], high: vec![1.0] },
                max_episode_steps: MAX_STEPS,
                state_names: vec!["position".into(), "velocity".into()],
            },
            position: -0.5,
            velocity: 0.0,
            state_is_f64: true,
            elapsed: 0,
        }
    }

    fn obs(&self) -> Vec<f64> {
        vec![self.position as f32 as f64, self.velocity as f32 as f64]
    }

    /// `force * power - 0.0025 * math.cos(3 * position)` as NumPy evaluates it: `force` stays
    /// an `np.float32` unless a bound (a Python float) wins the min/max, and an `np.float32`
    /// combined with a Python float gives an `np.float32`. `cos_arg` is `3 * position`, already
    /// in the state's precision; the cosine itself is Python's f64 `math.cos`.
    fn velocity_increment(a: f32, cos_arg: f64) -> f64 {
        let c = 0.0025 * cos_arg.cos();
        if (-1.0..=1.0).contains(&a) {
            f64::from(a * (POWER as f32) - c as f32)
        } else {
            f64::from(a).clamp(-1.0, 1.0) * POWER - c
        }
    }

    /// One step with a float64 state: the first step after a reset.
    fn step_f64(&self, a: f32) -> (f64, f64, bool) {
        let inc = Self::velocity_increment(a, 3.0 * self.position);
        let mut velocity = (self.velocity + inc).clamp(-MAX_SPEED, MAX_SPEED);
        let position = (self.position + velocity).clamp(MIN_POSITION, MAX_POSITION);
        if position == MIN_POSITION && velocity < 0.0 {
            velocity = 0.0;
        }
        let terminated = position >= GOAL_POSITION && velocity >= 0.0;
        (position, velocity, terminated)
    }

    /// One step with a float32 state (every step but the first after a reset).
    fn step_f32(&self, a: f32) -> (f64, f64, bool) {
        let pos = self.position as f32;
        let vel = self.velocity as f32;
        let inc = Self::velocity_increment(a, f64::from(3.0f32 * pos));
        // np.float32 + (np.float32 | python float) -> np.float32
        let inc = inc as f32;
        let mut velocity = vel + inc;
        // Clipping assigns Python floats; comparisons against them happen in f32 (NEP 50).
        let mut velocity_py: Option<f64> = None;
        if velocity > MAX_SPEED as f32 {
            velocity_py = Some(MAX_SPEED);
        } else if velocity < -(MAX_SPEED as f32) {
            velocity_py = Some(-MAX_SPEED);
        }
        if let Some(v) = velocity_py {
            velocity = v as f32;
        }
        let mut position = pos + velocity;
        let mut position_py: Option<f64> = None;
        if position > MAX_POSITION as f32 {
            position_py = Some(MAX_POSITION);
        } else if position < MIN_POSITION as f32 {
            position_py = Some(MIN_POSITION);
        }
        if let Some(p) = position_py {
            position = p as f32;
        }
        if position == MIN_POSITION as f32 && velocity < 0.0 {
            velocity = 0.0;
            velocity_py = Some(0.0);
        }
        let p = position_py.unwrap_or(f64::from(position));
        let v = velocity_py.unwrap_or(f64::from(velocity));
        let terminated = position >= GOAL_POSITION as f32 && velocity >= 0.0;
        (p, v, terminated)
    }
}

impl Env for MountainCar {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> super::Result<Vec<f64>> {
        // Gymnasium: np.array([np_random.uniform(low=-0.6, high=-0.4), 0]) (float64).
        let mut rng = NpRandom::from_seed(seed);
        self.position = rng.uniform(-0.6, -0.4);
        self.velocity = 0.0;
        self.state_is_f64 = true;
        self.elapsed = 0;
        Ok(self.obs())
    }

    fn reset_to(&mut self, state: &[f64]) -> super::Result<Vec<f64>> {
        check_state(&self.spec, state)?;
        self.position = state[0];
        self.velocity = state[1];
        self.state_is_f64 = true;
        self.elapsed = 0;
        Ok(self.obs())
    }

    fn state(&self) -> Vec<f64> {
        vec![self.position, self.velocity]
    }

    fn step(&mut self, action: &[f64]) -> super::Result<Step> {
        let a = action[0] as f32;
        let (p, v, terminated) = if self.state_is_f64 { self.step_f64(a) } else { self.step_f32(a) };
        let mut reward = if terminated { 100.0 } else { 0.0 };
        reward -= np_square(f64::from(a)) * 0.1; // math.pow(action[0], 2) * 0.1
        // self.state = np.array([position, velocity], dtype=np.float32)
        self.position = f64::from(p as f32);
        self.velocity = f64::from(v as f32);
        self.state_is_f64 = false;
        self.elapsed += 1;
        Ok(Step { obs: self.obs(), reward, terminated, truncated: self.elapsed >= MAX_STEPS })
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![self.position], vec![self.velocity])
    }

    fn frame(&mut self) -> super::Result<Frame> {
        let hill: Vec<[f64; 2]> = (0..=60)
            .map(|i| {
                let x = MIN_POSITION + (MAX_POSITION - MIN_POSITION) * f64::from(i) / 60.0;
                [x, height(x)]
            })
            .collect();
        let x = self.position;
        let flag = [GOAL_POSITION, height(GOAL_POSITION)];
        Ok(Frame {
            view: [MIN_POSITION, -0.1, MAX_POSITION, 1.1],
            shapes: vec![
                Shape::Polyline { points: hill, width: 0.01, color: Color([40, 40, 40]) },
                Shape::Line {
                    from: flag,
                    to: [flag[0], flag[1] + 0.1],
                    width: 0.008,
                    color: Color([40, 40, 40]),
                },
                Shape::Polygon {
                    points: vec![
                        [flag[0], flag[1] + 0.1],
                        [flag[0] + 0.05, flag[1] + 0.085],
                        [flag[0], flag[1] + 0.07],
                    ],
                    color: Color([204, 204, 0]),
                },
                Shape::Circle { center: [x, height(x) + 0.03], radius: 0.03, color: Color([60, 60, 200]) },
            ],
        })
    }
}

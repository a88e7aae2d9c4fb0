//! Gymnasium `Pendulum-v1`, ported exactly (gymnasium 1.4 `classic_control/pendulum.py`).
//!
//! State `(θ, θ̇)` in float64, θ = 0 upright; observation `(cos θ, sin θ, θ̇)` in float32.
//! NumPy promotes the float32 torque `u` with Python scalars to float32 (NEP 50), so the terms
//! `3/(m l²)·u` and `0.001·u²` are computed in f32 here as well, then widened.

use super::{
    BoxSpace, Color, Env, EnvSpec, Frame, Shape, Step, check_state, np_random::NpRandom, np_square,
    np_square_f32,
};
use std::f64::consts::PI;

/// Revision of these dynamics, for the results' records: raise it when a step's output changes.
pub const REVISION: u32 = 1;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;
const MAX_STEPS: usize = 200;

/// The pendulum swing-up task.
#[derive(Debug, Clone)]
pub struct Pendulum {
    spec: EnvSpec,
    th: f64,
    thdot: f64,
    last_u: f64,
    elapsed: usize,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

/// `((x + π) mod 2π) − π` with Python's floored modulo.
pub fn angle_normalize(x: f64) -> f64 {
    let b = 2.0 * PI;
    let mut m = (x + PI) % b;
    if m != 0.0 && (m < 0.0) != (b < 0.0) {
        m += b;
    }
    m - PI
}

impl Pendulum {
    /// A pendulum at rest upright; call [`Env::reset`] before use.
    pub fn new() -> Self {
        Pendulum {
            spec: EnvSpec {
                name: "pendulum".into(),
                reference: "gymnasium Pendulum-v1".into(),
                observation_space: BoxSpace {
                    low: vec![-1.0, -1.0, -MAX_SPEED],
                    high: vec![1.0, 1.0, MAX_SPEED],
                },
                action_space: BoxSpace { low: vec![-2.0], high: vec![2.0] },
                max_episode_steps: MAX_STEPS,
                state_names: vec!["theta".into(), "theta_dot".into()],
            },
            th: 0.0,
            thdot: 0.0,
            last_u: 0.0,
            elapsed: 0,
        }
    }

    fn obs(&self) -> Vec<f64> {
        [self.th.cos(), self.th.sin(), self.thdot].iter().map(|v| *v as f32 as f64).collect()
    }
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> super::Result<Vec<f64>> {
        // Gymnasium: np_random.uniform(low=[-π, -1], high=[π, 1]).
        let mut rng = NpRandom::from_seed(seed);
        self.th = rng.uniform(-PI, PI);
        self.thdot = rng.uniform(-1.0, 1.0);
        self.elapsed = 0;
        self.last_u = 0.0;
        Ok(self.obs())
    }

    fn reset_to(&mut self, state: &[f64]) -> super::Result<Vec<f64>> {
        check_state(&self.spec, state)?;
        self.th = state[0];
        self.thdot = state[1];
        self.elapsed = 0;
        Ok(self.obs())
    }

    fn state(&self) -> Vec<f64> {
        vec![self.th, self.thdot]
    }

    fn step(&mut self, action: &[f64]) -> super::Result<Step> {
        let u = (action[0] as f32).clamp(-MAX_TORQUE, MAX_TORQUE);
        // angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * (u**2), in NumPy's order and ops.
        let costs = np_square(angle_normalize(self.th))
            + 0.1 * np_square(self.thdot)
            + f64::from(0.001f32 * np_square_f32(u));
        let newthdot = self.thdot
            + (3.0 * G / (2.0 * L) * self.th.sin() + f64::from((3.0 / (M * L * L)) as f32 * u)) * DT;
        let newthdot = newthdot.clamp(-MAX_SPEED, MAX_SPEED);
        self.th += newthdot * DT;
        self.thdot = newthdot;
        self.last_u = f64::from(u);
        self.elapsed += 1;
        Ok(Step { obs: self.obs(), reward: -costs, terminated: false, truncated: self.elapsed >= MAX_STEPS })
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![self.th], vec![self.thdot])
    }

    fn frame(&mut self) -> super::Result<Frame> {
        // Gymnasium draws the rod rotated by θ + π/2 from the x axis: upright at θ = 0.
        let tip = [-self.th.sin() * L, self.th.cos() * L];
        Ok(Frame {
            view: [-1.3, -1.3, 1.3, 1.3],
            shapes: vec![
                Shape::Capsule { from: [0.0, 0.0], to: tip, radius: 0.1, color: Color([204, 77, 77]) },
                Shape::Circle { center: [0.0, 0.0], radius: 0.05, color: Color([30, 30, 30]) },
                // The torque applied last, as an arc-free arrow along x (sign and size).
                Shape::Line {
                    from: [0.0, -1.2],
                    to: [self.last_u * 0.5, -1.2],
                    width: 0.04,
                    color: Color([60, 60, 200]),
                },
            ],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_normalize_is_floored() {
        assert!((angle_normalize(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-12);
        assert!((angle_normalize(-3.0 * PI / 2.0) - PI / 2.0).abs() < 1e-12);
        assert_eq!(angle_normalize(0.0), 0.0);
    }

    #[test]
    fn reset_matches_gymnasium_seed_zero() {
        // gym.make("Pendulum-v1").reset(seed=0)[0], float32
        let mut env = Pendulum::new();
        let obs = env.reset(0).unwrap();
        let want: [f64; 3] = [0.652016282081604, 0.758204996585846, -0.46042656898498535];
        for (o, w) in obs.iter().zip(want) {
            assert_eq!(*o, w, "{obs:?}");
        }
    }
}

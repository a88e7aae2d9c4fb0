//! The plane a built-in environment's states are drawn on, for the pictures that place many
//! states at once (the reward-bias map, the stitching inspector): the maze floor for the point
//! mazes (x, y in the frame's world units), the phase plane for pendulum (θ, θ̇) and mountain
//! car (position, velocity), and for Gymnasium's planar robots (hopper, walker2d, halfcheetah)
//! the plane of forward velocity and torso height, where hopping, falling and running apart.

use super::{Frame, Shape};
use serde::Serialize;

/// A 2-D view of an environment's states.
#[derive(Debug, Clone, Serialize)]
pub struct Plane {
    /// The environment.
    pub env: String,
    /// Names of the two axes.
    pub axes: [&'static str; 2],
    /// `[x_min, y_min, x_max, y_max]`.
    pub bounds: [f64; 4],
    /// What to draw under the points (the maze's floor, walls and goal; nothing for phase
    /// planes).
    pub background: Vec<Shape>,
}

impl Plane {
    /// The plane of built-in environment `env` (`None` for others).
    pub fn of(env: &str) -> Option<Plane> {
        let phase = |axes, bounds| Plane { env: env.to_string(), axes, bounds, background: Vec::new() };
        match env {
            "pendulum" => Some(phase(["θ", "θ̇"], [-std::f64::consts::PI, -8.0, std::f64::consts::PI, 8.0])),
            "mountain-car" => Some(phase(["position", "velocity"], [-1.2, -0.07, 0.6, 0.07])),
            e if e.starts_with("point-maze-") => {
                let mut env = super::make(e).ok()?;
                env.reset(0).ok()?;
                let Frame { view, mut shapes } = env.frame().ok()?;
                // The ball is the frame's last shape; the rest is the maze.
                shapes.pop();
                Some(Plane { env: e.to_string(), axes: ["x", "y"], bounds: view, background: shapes })
            }
            e => planar_robot(e).map(|(_, bounds, height)| phase(["forward velocity", height], bounds)),
        }
    }

    /// Where observation `obs` lies on the plane.
    pub fn point(&self, obs: &[f32]) -> Option<[f64; 2]> {
        let f = |i: usize| obs.get(i).map(|v| f64::from(*v));
        match self.env.as_str() {
            // Observation (cos θ, sin θ, θ̇).
            "pendulum" => Some([f(1)?.atan2(f(0)?), f(2)?]),
            // Gymnasium's planar robots: qpos without root x, then qvel from root x velocity;
            // the torso's height is the first value.
            e => match planar_robot(e) {
                Some((vx, _, _)) => Some([f(vx)?, f(0)?]),
                // Observation (position, velocity); the maze's (x, y, vx, vy).
                None => Some([f(0)?, f(1)?]),
            },
        }
    }

    /// The cell of a `grid` × `grid` raster that `p` falls in (row-major, y up), if inside.
    pub fn cell(&self, p: [f64; 2], grid: usize) -> Option<usize> {
        let [x0, y0, x1, y1] = self.bounds;
        let u = (p[0] - x0) / (x1 - x0);
        let v = (p[1] - y0) / (y1 - y0);
        if !(0.0..=1.0).contains(&u) || !(0.0..=1.0).contains(&v) {
            return None;
        }
        let i = ((u * grid as f64) as usize).min(grid - 1);
        let j = ((v * grid as f64) as usize).min(grid - 1);
        Some(j * grid + i)
    }
}

/// For Gymnasium's planar robots: where the root's forward velocity sits in the observation
/// (the positions but root x come first), the plane's bounds (velocity from a step back to a
/// sprint; height from the fall limit to a jump) and what the first value is (hopper's and
/// walker's torso height; the cheetah's root slide, 0 at rest).
fn planar_robot(env: &str) -> Option<(usize, [f64; 4], &'static str)> {
    let id = env.strip_prefix(super::gym::PREFIX)?;
    match id.split_once('-')?.0 {
        "Hopper" => Some((5, [-1.0, 0.6, 4.0, 1.8], "torso height")),
        "Walker2d" => Some((8, [-2.0, 0.7, 6.0, 2.1], "torso height")),
        "HalfCheetah" => Some((8, [-4.0, -0.6, 14.0, 0.6], "root height from rest")),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_land_in_the_cells_of_their_plane() {
        let p = Plane::of("pendulum").unwrap();
        // θ = π/2: cos 0, sin 1; θ̇ = 0 → the cell at 3/4 across, half way up.
        let pt = p.point(&[0.0, 1.0, 0.0]).unwrap();
        assert!((pt[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        assert_eq!(p.cell(pt, 4), Some(2 * 4 + 3));
        assert_eq!(p.cell([0.0, 9.0], 4), None, "outside the bounds");
        let m = Plane::of("point-maze-umaze").unwrap();
        assert!(!m.background.is_empty(), "the maze is drawn under the points");
        let mut env = crate::envs::make("point-maze-umaze").unwrap();
        env.reset(0).unwrap();
        assert_eq!(m.background.len(), env.frame().unwrap().shapes.len() - 1, "all but the ball");
        // Hopper's observation: z, 4 angles, then vx: (vx, z).
        let h = Plane::of("gym:Hopper-v4").unwrap();
        let mut obs = [0.0f32; 11];
        (obs[0], obs[5]) = (1.25, 2.5);
        assert_eq!(h.point(&obs).unwrap(), [2.5, 1.25]);
        assert_eq!(Plane::of("gym:Walker2d-v5").unwrap().point(&[0.5; 17]).unwrap(), [0.5, 0.5]);
        assert!(Plane::of("gym:AdroitHandPen-v1").is_none(), "no plane for a hand");
    }
}

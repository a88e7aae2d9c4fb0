//! D4RL's maze2d point mass (`d4rl/pointmaze/maze_model.py`), with its maps, goal cells,
//! resets, rewards and step limits.
//!
//! Coordinates are MuJoCo's qpos: the ball sits in cell `(w, h)` (row `w`, column `h` of the
//! map string) at qpos `(w, h)`. D4RL places the particle body at world (1.2, 1.2) and the wall
//! of cell `(w, h)` at world `(w + 1, h + 1)`, so in qpos coordinates a cell spans
//! `[w − 0.7, w + 0.3] × [h − 0.7, h + 0.3]`: the ball rests 0.2 off the cell centre, as in D4RL.
//!
//! Dynamics: `point.xml` is a sphere (r = 0.1, density 1000: m = 4.18879) on two slide joints
//! with damping 1, motors of gear 100, ctrl clipped to ±1, `timestep 0.01`, Euler. D4RL clips
//! qvel to ±5 before each step. MuJoCo's Euler integrates joint damping implicitly, so in free
//! space one step is, exactly (reference/envs-data.md §6):
//!   v' = v + h (gear·u − d·v) / (m + h·d),   q' = q + h·v'.
//! At walls MuJoCo's soft contact (margin 0.002) lets the ball sink ~3 mm and slide in a
//! solver-dependent way; this port uses a deterministic rule instead: the ball's bounding square
//! never overlaps a wall cell. A step that ends clear of the walls is taken whole; one that
//! does not moves along x then y, stopping (normal velocity zeroed) at the face it hits. Each step moves at most 0.05 (|v| ≤ 5 after the clip), far less than a cell, so
//! the ball can never tunnel through a wall.
//!
//! Goal: always the map's `G` cell. D4RL registers `maze2d-medium-v1` with `reset_target=True`
//! (a random goal cell at each reset, D4RL `pointmaze/__init__.py`) while the umaze and large
//! tasks keep `G`; preflab keeps `G` for all three so that a dataset's rewards and its
//! evaluation always refer to the same goal.

use super::{BoxSpace, Color, Env, EnvSpec, Frame, Shape, Step, check_state, np_random::NpRandom};

/// Revision of these dynamics, for the results' records (`bench paper`): raise it when a
/// change alters what a step returns. 2: a step that ends clear of the walls is taken whole
/// (commit 0b7d3eb; 1 moved x then y on every step).
pub const REVISION: u32 = 2;

const RADIUS: f64 = 0.1;
const DT: f64 = 0.01;
const GEAR: f64 = 100.0;
const DAMPING: f64 = 1.0;
const MAX_QVEL: f64 = 5.0;
/// Cell `(w, h)` spans `[w − CELL_LO, w + CELL_HI]` on each axis (see the module doc).
const CELL_LO: f64 = 0.7;
const CELL_HI: f64 = 0.3;

/// Mass of the sphere: density 1000 × 4/3 π r³ (MuJoCo's `inertiafromgeom`).
pub fn ball_mass() -> f64 {
    1000.0 * 4.0 / 3.0 * std::f64::consts::PI * RADIUS.powi(3)
}

/// How far a given start may overlap a wall and still be accepted (moved onto the face):
/// MuJoCo's soft contacts let the ball sink about 3 mm when pushed and over 2 cm when it hits a
/// wall fast (seen in the golden traces), so D4RL rows hold such states. Half the radius.
pub const SINK: f64 = 0.05;

/// The highest speed after a step: the pre-step clip to ±5, then one step of full thrust.
fn max_speed_after_step() -> f64 {
    MAX_QVEL + DT * (GEAR - DAMPING * MAX_QVEL) / (ball_mass() + DT * DAMPING)
}

/// The three D4RL maze2d maps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MazeLayout {
    /// `maze2d-umaze`: 5×5, 300 steps.
    UMaze,
    /// `maze2d-medium`: 8×8, 600 steps.
    Medium,
    /// `maze2d-large`: 9×12, 800 steps.
    Large,
}

/// The reward rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RewardKind {
    /// 1 when within 0.5 of the goal, else 0 (`maze2d-*-v1`).
    Sparse,
    /// `exp(−distance to goal)` (`maze2d-*-dense-v1`).
    Dense,
}

impl MazeLayout {
    /// The map as D4RL writes it (`#` wall, `O` open, `G` goal), one string per row `w`.
    pub fn rows(self) -> &'static [&'static str] {
        match self {
            MazeLayout::UMaze => &["#####", "#GOO#", "###O#", "#OOO#", "#####"],
            MazeLayout::Medium => &[
                "########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OG#",
                "########",
            ],
            MazeLayout::Large => &[
                "############",
                "#OOOO#OOOOO#",
                "#O##O#O#O#O#",
                "#OOOOOO#OOO#",
                "#O####O###O#",
                "#OO#O#OOOOO#",
                "##O#O#O#O###",
                "#OO#OOO#OGO#",
                "############",
            ],
        }
    }

    /// D4RL's `max_episode_steps`.
    pub fn max_episode_steps(self) -> usize {
        match self {
            MazeLayout::UMaze => 300,
            MazeLayout::Medium => 600,
            MazeLayout::Large => 800,
        }
    }

    fn slug(self) -> &'static str {
        match self {
            MazeLayout::UMaze => "umaze",
            MazeLayout::Medium => "medium",
            MazeLayout::Large => "large",
        }
    }

    /// Number of rows (the x extent) and columns (the y extent).
    pub fn size(self) -> (usize, usize) {
        (self.rows().len(), self.rows()[0].len())
    }

    /// Whether cell `(w, h)` is a wall; cells outside the map count as walls.
    pub fn is_wall(self, w: i64, h: i64) -> bool {
        let rows = self.rows();
        if w < 0 || h < 0 || w as usize >= rows.len() || h as usize >= rows[0].len() {
            return true;
        }
        rows[w as usize].as_bytes()[h as usize] == b'#'
    }

    /// All open cells (`O` and `G`) in row-major order: the cells of D4RL's
    /// `empty_and_goal_locations` (which lists the goal last).
    pub fn open_cells(self) -> Vec<(i64, i64)> {
        let mut cells = Vec::new();
        for (w, row) in self.rows().iter().enumerate() {
            for (h, c) in row.bytes().enumerate() {
                if c != b'#' {
                    cells.push((w as i64, h as i64));
                }
            }
        }
        cells
    }

    /// The goal cell `G`.
    pub fn goal(self) -> (i64, i64) {
        for (w, row) in self.rows().iter().enumerate() {
            if let Some(h) = row.find('G') {
                return (w as i64, h as i64);
            }
        }
        unreachable!("every built-in map has a G cell")
    }

    /// The cell holding point `(x, y)`.
    pub fn cell_of(x: f64, y: f64) -> (i64, i64) {
        ((x + CELL_LO).floor() as i64, (y + CELL_LO).floor() as i64)
    }

    /// Whether a disc's bounding square at `(x, y)` overlaps any wall cell.
    pub fn square_hits_wall(self, x: f64, y: f64) -> bool {
        // Shrink by a hair so that touching a face is not overlapping it.
        const EPS: f64 = 1e-12;
        let (w0, h0) = Self::cell_of(x - RADIUS + EPS, y - RADIUS + EPS);
        let (w1, h1) = Self::cell_of(x + RADIUS - EPS, y + RADIUS - EPS);
        (w0..=w1).any(|w| (h0..=h1).any(|h| self.is_wall(w, h)))
    }

    /// `(x, y)` if the ball is clear of the walls there; else the nearest clear position with
    /// each coordinate moved by at most [`SINK`] onto a wall face; `None` if there is none.
    pub fn settle(self, x: f64, y: f64) -> Option<[f64; 2]> {
        if !self.square_hits_wall(x, y) {
            return Some([x, y]);
        }
        // Per axis: stay, put the high edge on the low face of the cell it is in, or the low
        // edge on the high face of its cell.
        let candidates = |v: f64| {
            [
                v,
                (v + RADIUS + CELL_LO).floor() - CELL_LO - RADIUS,
                (v - RADIUS + CELL_LO).floor() + CELL_HI + RADIUS,
            ]
        };
        let mut best: Option<(f64, [f64; 2])> = None;
        for cx in candidates(x) {
            for cy in candidates(y) {
                let moved = (cx - x).abs() + (cy - y).abs();
                let close = (cx - x).abs() <= SINK && (cy - y).abs() <= SINK;
                if close && !self.square_hits_wall(cx, cy) && best.is_none_or(|(d, _)| moved < d) {
                    best = Some((moved, [cx, cy]));
                }
            }
        }
        best.map(|(_, p)| p)
    }
}

/// The maze2d point-mass environment.
#[derive(Debug, Clone)]
pub struct PointMaze {
    spec: EnvSpec,
    layout: MazeLayout,
    reward: RewardKind,
    mass: f64,
    qpos: [f64; 2],
    qvel: [f64; 2],
    target: [f64; 2],
    elapsed: usize,
}

impl PointMaze {
    /// A maze with the ball at the goal; call [`Env::reset`] before use.
    pub fn new(layout: MazeLayout, reward: RewardKind) -> Self {
        let (rows, cols) = layout.size();
        let suffix = if reward == RewardKind::Dense { "-dense" } else { "" };
        let (gw, gh) = layout.goal();
        let lo = -CELL_LO + RADIUS;
        PointMaze {
            spec: EnvSpec {
                name: format!("point-maze-{}{suffix}", layout.slug()),
                reference: format!("D4RL maze2d-{}{suffix}-v1 (MuJoCo point mass)", layout.slug()),
                observation_space: BoxSpace {
                    low: vec![lo, lo, -max_speed_after_step(), -max_speed_after_step()],
                    high: vec![
                        rows as f64 - 1.0 + CELL_HI - RADIUS,
                        cols as f64 - 1.0 + CELL_HI - RADIUS,
                        max_speed_after_step(),
                        max_speed_after_step(),
                    ],
                },
                action_space: BoxSpace { low: vec![-1.0; 2], high: vec![1.0; 2] },
                max_episode_steps: layout.max_episode_steps(),
                state_names: vec!["x".into(), "y".into(), "vx".into(), "vy".into()],
            },
            layout,
            reward,
            mass: ball_mass(),
            qpos: [gw as f64, gh as f64],
            qvel: [0.0; 2],
            target: [gw as f64, gh as f64],
            elapsed: 0,
        }
    }

    /// The map.
    pub fn layout(&self) -> MazeLayout {
        self.layout
    }

    /// The goal point (the `G` cell, as D4RL's `set_target(goal_locations[0])`).
    pub fn target(&self) -> [f64; 2] {
        self.target
    }

    fn obs(&self) -> Vec<f64> {
        vec![self.qpos[0], self.qpos[1], self.qvel[0], self.qvel[1]]
    }

    /// The reward at a ball position.
    pub fn reward_at(&self, x: f64, y: f64) -> f64 {
        let d = ((x - self.target[0]).powi(2) + (y - self.target[1]).powi(2)).sqrt();
        match self.reward {
            RewardKind::Sparse => {
                if d <= 0.5 {
                    1.0
                } else {
                    0.0
                }
            }
            RewardKind::Dense => (-d).exp(),
        }
    }

    /// Moves along one axis by `dq`, stopping at the first wall face; returns whether it hit.
    fn slide(&mut self, axis: usize, dq: f64) -> bool {
        let mut p = self.qpos;
        p[axis] += dq;
        if !self.layout.square_hits_wall(p[0], p[1]) {
            self.qpos = p;
            return false;
        }
        // The leading edge entered a wall cell: put the edge on that cell's face.
        let edge = p[axis] + RADIUS * dq.signum();
        let cell = (edge + CELL_LO).floor();
        p[axis] = if dq > 0.0 { cell - CELL_LO - RADIUS } else { cell + CELL_HI + RADIUS };
        // Never move backwards past the starting point (a start exactly on a face).
        if (p[axis] - self.qpos[axis]) * dq < 0.0 {
            p[axis] = self.qpos[axis];
        }
        self.qpos = p;
        true
    }
}

impl Env for PointMaze {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> super::Result<Vec<f64>> {
        // D4RL reset_model: a uniform open cell, position noise U(±0.1), qvel ~ N(0, 0.1²).
        let mut rng = NpRandom::from_seed(seed);
        let cells = self.layout.open_cells();
        let (w, h) = cells[rng.below(cells.len())];
        self.qpos = [w as f64 + rng.uniform(-0.1, 0.1), h as f64 + rng.uniform(-0.1, 0.1)];
        self.qvel = [rng.normal() * 0.1, rng.normal() * 0.1];
        self.elapsed = 0;
        Ok(self.obs())
    }

    fn reset_to(&mut self, state: &[f64]) -> super::Result<Vec<f64>> {
        check_state(&self.spec, state)?;
        // States from MuJoCo (D4RL rows) may have the ball sunk a few mm into a wall.
        let Some(qpos) = self.layout.settle(state[0], state[1]) else {
            return Err(super::Error::BadState {
                env: self.spec.name.clone(),
                problem: format!(
                    "the ball at ({}, {}) overlaps a wall by more than {SINK} (radius {RADIUS})",
                    state[0], state[1]
                ),
            });
        };
        self.qpos = qpos;
        self.qvel = [state[2], state[3]];
        self.elapsed = 0;
        Ok(self.obs())
    }

    fn state(&self) -> Vec<f64> {
        self.obs()
    }

    fn step(&mut self, action: &[f64]) -> super::Result<Step> {
        let m_eff = self.mass + DT * DAMPING;
        let mut dq = [0.0; 2];
        for i in 0..2 {
            let u = f64::from((action[i] as f32).clamp(-1.0, 1.0));
            let v = self.qvel[i].clamp(-MAX_QVEL, MAX_QVEL);
            let v_next = v + DT * (GEAR * u - DAMPING * v) / m_eff;
            self.qvel[i] = v_next;
            dq[i] = DT * v_next;
        }
        // A move that ends clear of every wall is taken whole: the ball is a disc, and moving
        // x first could catch the bounding square on a corner the disc passes (seen in a fresh
        // MuJoCo trace: moving past the corner of a wall cell diagonally, the x-first rule
        // stopped the ball 3.8 mm short with its x velocity zeroed).
        let whole = [self.qpos[0] + dq[0], self.qpos[1] + dq[1]];
        if !self.layout.square_hits_wall(whole[0], whole[1]) {
            self.qpos = whole;
        } else {
            for (axis, d) in dq.into_iter().enumerate() {
                if self.slide(axis, d) {
                    self.qvel[axis] = 0.0;
                }
            }
        }
        self.elapsed += 1;
        Ok(Step {
            obs: self.obs(),
            reward: self.reward_at(self.qpos[0], self.qpos[1]),
            terminated: false,
            truncated: self.elapsed >= self.spec.max_episode_steps,
        })
    }

    fn frame(&mut self) -> super::Result<Frame> {
        let (rows, cols) = self.layout.size();
        let wall = Color([90, 90, 110]);
        let mut shapes = vec![Frame::rect(
            -CELL_LO,
            -CELL_LO,
            rows as f64 - CELL_LO,
            cols as f64 - CELL_LO,
            Color([245, 245, 240]),
        )];
        for w in 0..rows as i64 {
            for h in 0..cols as i64 {
                if self.layout.is_wall(w, h) {
                    let (x, y) = (w as f64, h as f64);
                    shapes.push(Frame::rect(x - CELL_LO, y - CELL_LO, x + CELL_HI, y + CELL_HI, wall));
                }
            }
        }
        shapes.push(Shape::Circle { center: self.target, radius: 0.5, color: Color([200, 235, 200]) });
        shapes.push(Shape::Circle { center: self.target, radius: 0.1, color: Color([40, 160, 60]) });
        shapes.push(Shape::Circle { center: self.qpos, radius: RADIUS, color: Color([40, 80, 220]) });
        Ok(Frame { view: [-CELL_LO, -CELL_LO, rows as f64 - CELL_LO, cols as f64 - CELL_LO], shapes })
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        (self.qpos.to_vec(), self.qvel.to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goals_are_d4rl_cells() {
        assert_eq!(MazeLayout::UMaze.goal(), (1, 1));
        assert_eq!(MazeLayout::Medium.goal(), (6, 6));
        assert_eq!(MazeLayout::Large.goal(), (7, 9));
    }

    #[test]
    fn ball_never_enters_a_wall_under_full_thrust() {
        for layout in [MazeLayout::UMaze, MazeLayout::Medium, MazeLayout::Large] {
            let mut env = PointMaze::new(layout, RewardKind::Sparse);
            for seed in 0..20 {
                env.reset(seed).unwrap();
                let mut rng = NpRandom::from_seed(seed + 1000);
                let mut a = [1.0, 1.0];
                for t in 0..2000 {
                    if t % 37 == 0 {
                        a = [rng.uniform(-1.0, 1.0).signum(), rng.uniform(-1.0, 1.0).signum()];
                    }
                    env.step(&a).unwrap();
                    let [x, y] = env.qpos;
                    assert!(!layout.square_hits_wall(x, y), "{layout:?} seed {seed} t {t}: ({x}, {y})");
                }
            }
        }
    }

    #[test]
    fn ball_pushed_diagonally_into_a_wall_slides_along_it() {
        // U-maze row w = 1 is open for h = 1..=3 and has the wall row w = 0 below it in x:
        // the face is at x = 0.3, so the ball touches it at x = 0.4.
        let mut env = PointMaze::new(MazeLayout::UMaze, RewardKind::Sparse);
        env.reset_to(&[0.4, 1.0, 0.0, 0.0]).unwrap();
        for _ in 0..25 {
            env.step(&[-1.0, 1.0]).unwrap();
        }
        let [x, y] = env.qpos;
        assert!((x - 0.4).abs() < 1e-12, "held at the face, x = {x}");
        assert!(y > 1.5 && y < 3.2, "slid along the wall, y = {y}");
        assert_eq!(env.qvel[0], 0.0, "normal velocity zeroed");
        assert!(env.qvel[1] > 1.0);
    }

    #[test]
    fn ball_passing_a_wall_corner_diagonally_keeps_its_speed() {
        // MuJoCo 3 (golden_traces.py, seed 855480, medium maze, case 0, step 39): the ball's
        // square overlaps wall cell (3, 1) in x at its old y but not at its new y, so the disc
        // passes the corner. Moving x first stopped it at x = 2.2 with vx = 0.
        let mut env = PointMaze::new(MazeLayout::Medium, RewardKind::Dense);
        env.reset_to(&[2.1833121199350978, 1.3994346178858348, 1.8159453618560386, 0.8561531092212664])
            .unwrap();
        let got = env.step(&[1.0220822095870972, 1.2603182792663574]).unwrap().obs;
        let want = [2.2038099627050434, 1.4103573969103151, 2.049784276994546, 1.0922779024480396];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-12, "{got:?} vs MuJoCo {want:?}");
        }
    }

    #[test]
    fn slightly_sunk_starts_are_settled_onto_the_face() {
        let env = PointMaze::new(MazeLayout::UMaze, RewardKind::Sparse);
        let layout = env.layout();
        let p = layout.settle(0.397, 1.0).unwrap();
        assert!((p[0] - 0.4).abs() < 1e-12 && p[1] == 1.0, "{p:?}");
        // In a corner both axes move.
        let p = layout.settle(0.395, 0.396).unwrap();
        assert!(
            !layout.square_hits_wall(p[0], p[1]) && (p[0] - 0.4).abs() < 1e-12 && (p[1] - 0.4).abs() < 1e-12
        );
        assert!(layout.settle(0.3, 1.0).is_none(), "10 cm deep is not a MuJoCo sink");
        assert!(layout.settle(0.34, 1.0).is_none(), "6 cm is more than SINK");
    }

    #[test]
    fn free_space_step_is_closed_form() {
        let mut env = PointMaze::new(MazeLayout::Large, RewardKind::Dense);
        env.reset_to(&[3.0, 3.0, 0.5, -0.25]).unwrap();
        let s = env.step(&[0.3, -0.7]).unwrap();
        let m = ball_mass() + 0.01;
        let u = f64::from(0.3f32);
        let vx = 0.5 + 0.01 * (100.0 * u - 0.5) / m;
        assert!((s.obs[2] - vx).abs() < 1e-15);
        assert!((s.obs[0] - (3.0 + 0.01 * vx)).abs() < 1e-15);
    }
}

//! The point mazes' controllers: D4RL's BFS-and-PD waypoint scheme between cells, and D4RL's
//! own `WaypointController` with its `generate_maze2d_datasets.py --noisy` run.

use super::*;
use crate::data::Result;
use crate::envs::{MazeLayout, PointMaze, RewardKind};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::collections::VecDeque;

/// Shortest-path next hops between all cells of a maze, computed once per controller (one
/// BFS per target cell), so a step costs a table lookup.
pub(super) struct Waypoints {
    pub(super) layout: MazeLayout,
    pub(super) cols: usize,
    /// `next[to * n + from]`: the neighbour of `from` one step closer to `to`.
    pub(super) next: Vec<Option<(i64, i64)>>,
}

impl Waypoints {
    pub(super) fn new(layout: MazeLayout) -> Self {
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
    pub(super) fn next_cell(&self, from: (i64, i64), to: (i64, i64)) -> Option<(i64, i64)> {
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
    pub(super) fn aim(&self, pos: [f64; 2], target: [f64; 2]) -> [f64; 2] {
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

/// D4RL's `WaypointController` (`d4rl/pointmaze/waypoint_controller.py`, p = 10, d = −1,
/// thresholds 0.1), which made the `maze2d-*-v1` files.
///
/// A new target cell (the target rounded, as `gridify_state`) gets a plan: the cells of a
/// shortest path from the ball's cell, each intermediate one offset by −U(0, 0.2) per axis,
/// the last the target cell's centre. The controller steers at the current waypoint and moves
/// to the next only when within 0.1 of it and slow (the position moved under 0.1 since the last
/// call); the leg is solved within 0.1 of the target cell's centre, slow.
pub(super) struct D4rlWaypoints {
    /// `_target`: the cell of the current target.
    pub(super) target: Option<(i64, i64)>,
    pub(super) plan: Vec<[f64; 2]>,
    pub(super) next: usize,
    /// `_waypoint_prev_loc`: the position at the last call (the start *cell* after a new plan,
    /// as D4RL sets it).
    pub(super) prev: [f64; 2],
}

/// `(int(round(x)), int(round(y)))`: Python rounds half to even.
pub(super) fn gridify(p: [f64; 2]) -> (i64, i64) {
    (p[0].round_ties_even() as i64, p[1].round_ties_even() as i64)
}

impl D4rlWaypoints {
    pub(super) fn new() -> Self {
        D4rlWaypoints { target: None, plan: Vec::new(), next: 0, prev: [0.0; 2] }
    }

    /// `_new_target`: the plan from `start` to `target`'s cell. D4RL walks q-iteration's argmax
    /// (at most 100 steps); a BFS next-cell table gives the same shortest paths.
    pub(super) fn plan(
        &mut self,
        paths: &Waypoints,
        start: [f64; 2],
        target: (i64, i64),
        rng: &mut ChaCha8Rng,
    ) {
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
    pub(super) fn act(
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
    pub(super) fn waypoint_run(&mut self, steps: usize, progress: &mut dyn FnMut(usize)) -> Result<()> {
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

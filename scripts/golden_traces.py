#!/usr/bin/env python3
"""Record golden traces of the reference environments that preflab's built-in envs port.

  pendulum      gymnasium Pendulum-v1
  mountain-car  gymnasium MountainCarContinuous-v0
  point-maze-*  D4RL maze2d's MuJoCo point mass (the MJCF of d4rl/pointmaze/maze_model.py,
                stepped with the `mujoco` bindings exactly as MazeEnv.step does)

Each trace file holds cases: a start (an internal state, or a reset seed), the actions, and
every step's obs/reward/terminated/truncated. tests/envs_golden.rs replays the committed ones;
tests/python_crosscheck.rs runs this script with a fresh seed and replays those too.

usage: golden_traces.py --out DIR [--seed S]
"""
import argparse
import json
import os

import gymnasium as gym
import mujoco
import numpy as np

MAZES = {
    "umaze": ["#####", "#GOO#", "###O#", "#OOO#", "#####"],
    "medium": ["########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#",
               "#OOO#OG#", "########"],
    "large": ["############", "#OOOO#OOOOO#", "#O##O#O#O#O#", "#OOOOOO#OOO#", "#O####O###O#",
              "#OO#O#OOOOO#", "##O#O#O#O###", "#OO#OOO#OGO#", "############"],
}
LIMITS = {"umaze": 300, "medium": 600, "large": 800}


def point_maze_xml(rows):
    """D4RL's point_maze(maze_str) model, minus render-only assets. `coordinate="local"` is
    dropped: it is MuJoCo's only mode now and the attribute no longer parses."""
    walls = []
    for w, row in enumerate(rows):
        for h, c in enumerate(row):
            if c == "#":
                walls.append(
                    f'<geom conaffinity="1" type="box" name="wall_{w}_{h}" '
                    f'pos="{w + 1.0} {h + 1.0} 0" size="0.5 0.5 0.2"/>')
    return f"""<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom conaffinity="1" type="plane" pos="0 0 0" size="40 40 0.25"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" contype="1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    {''.join(walls)}
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>"""


def floats(a):
    return [float(x) for x in np.asarray(a).ravel()]


def step_line(obs, r, term, trunc, **extra):
    d = {"obs": floats(obs), "reward": float(r), "terminated": bool(term), "truncated": bool(trunc)}
    d.update(extra)
    return d


def gym_case(env, start, actions=None, policy=None, n=None):
    """Runs one case; `start` is {"state": [...]} or {"seed": s}."""
    if "seed" in start:
        env.reset(seed=start["seed"])
    else:
        env.reset(seed=0)
        env.unwrapped.state = np.array(start["state"], dtype=np.float64)
    obs = None
    acts, steps = [], []
    for t in range(n if actions is None else len(actions)):
        a = actions[t] if actions is not None else policy(obs)
        a = np.asarray(a, dtype=np.float32)
        obs, r, term, trunc, _ = env.step(a)
        acts.append(floats(a))
        steps.append(step_line(obs, r, term, trunc))
        if term or trunc:
            break
    return dict(start, actions=acts, steps=steps)


def pendulum(rng):
    env = gym.make("Pendulum-v1")
    cases = []
    for _ in range(6):
        state = [float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-8, 8))]
        acts = rng.uniform(-3, 3, size=(200, 1))  # beyond ±2: clipping is part of the test
        cases.append(gym_case(env, {"state": state}, acts))
    for _ in range(3):
        seed = int(rng.integers(0, 2**31))
        cases.append(gym_case(env, {"seed": seed}, rng.uniform(-2, 2, size=(200, 1))))
    return {"env": "pendulum", "reference": f"gymnasium {gym.__version__} Pendulum-v1", "cases": cases}


def mountain_car(rng):
    env = gym.make("MountainCarContinuous-v0")
    cases = []
    for _ in range(4):
        state = [float(rng.uniform(-1.2, 0.6)), float(rng.uniform(-0.07, 0.07))]
        acts = rng.uniform(-1.5, 1.5, size=(999, 1))  # unclipped actions enter the reward
        cases.append(gym_case(env, {"state": state}, acts))
    for _ in range(3):
        # Pump along the velocity until the flag: exercises termination and the +100.
        seed = int(rng.integers(0, 2**31))
        gain = float(rng.uniform(0.6, 1.3))
        pump = lambda obs: [gain if obs is None or obs[1] >= 0 else -gain]
        cases.append(gym_case(env, {"seed": seed}, policy=pump, n=999))
    # Start at the left wall moving left: the position clip and the velocity reset.
    cases.append(gym_case(env, {"state": [-1.19, -0.05]}, rng.uniform(-1, 0, size=(50, 1))))
    return {"env": "mountain-car", "reference": f"gymnasium {gym.__version__} MountainCarContinuous-v0",
            "cases": cases}


def square_clear_of_walls(rows, x, y, clearance):
    """Whether the ball's bounding square, grown by `clearance`, misses every wall cell.
    Cell (w, h) spans [w - 0.7, w + 0.3] x [h - 0.7, h + 0.3] in qpos coordinates."""
    r = 0.1 + clearance
    for w in range(int(np.floor(x - r + 0.7)), int(np.floor(x + r + 0.7)) + 1):
        for h in range(int(np.floor(y - r + 0.7)), int(np.floor(y + r + 0.7)) + 1):
            if w < 0 or h < 0 or w >= len(rows) or h >= len(rows[0]) or rows[w][h] == "#":
                return False
    return True


def point_maze(rng, layout, dense):
    rows = MAZES[layout]
    model = mujoco.MjModel.from_xml_string(point_maze_xml(rows))
    data = mujoco.MjData(model)
    goal = next((w, row.index("G")) for w, row in enumerate(rows) if "G" in row)
    target = np.array(goal, dtype=np.float64)
    open_cells = [(w, h) for w, row in enumerate(rows) for h, c in enumerate(row) if c != "#"]
    cases = []
    for _ in range(6):
        w, h = open_cells[rng.integers(len(open_cells))]
        qpos = np.array([w + rng.uniform(-0.1, 0.1), h + rng.uniform(-0.1, 0.1)])
        qvel = rng.uniform(-3, 3, size=2)
        mujoco.mj_resetData(model, data)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        mujoco.mj_forward(model, data)
        acts, steps = [], []
        for t in range(min(LIMITS[layout], 150)):
            a = rng.uniform(-1.5, 1.5, size=2).astype(np.float32)
            # MazeEnv.step: clip the action, clip qvel (set_state), one mj_step.
            action = np.clip(a, -1.0, 1.0)
            data.qvel[:] = np.clip(data.qvel, -5.0, 5.0)
            mujoco.mj_forward(model, data)
            data.ctrl[:] = action
            mujoco.mj_step(model, data)
            ob = np.concatenate([data.qpos, data.qvel]).ravel()
            dist = np.linalg.norm(ob[0:2] - target)
            r = np.exp(-dist) if dense else (1.0 if dist <= 0.5 else 0.0)
            # MuJoCo's soft contact starts within margin 0.002; leave a little more room.
            free = square_clear_of_walls(rows, ob[0], ob[1], 0.01)
            acts.append(floats(a))
            steps.append(step_line(ob, r, False, t + 1 >= LIMITS[layout], free_space=free))
        cases.append({"state": floats(np.concatenate([qpos, qvel])), "actions": acts, "steps": steps})
    name = f"point-maze-{layout}" + ("-dense" if dense else "")
    return {"env": name, "reference": f"mujoco {mujoco.__version__} D4RL maze2d point mass",
            "ball_mass": float(model.body_mass[1]), "cases": cases}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    traces = [pendulum(rng), mountain_car(rng), point_maze(rng, "umaze", False),
              point_maze(rng, "medium", True), point_maze(rng, "large", False)]
    for t in traces:
        t["seed"] = args.seed
        path = os.path.join(args.out, f"{t['env']}.json")
        with open(path, "w") as f:
            json.dump(t, f, separators=(",", ":"))
        print(f"{path}: {len(t['cases'])} cases, {sum(len(c['steps']) for c in t['cases'])} steps")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Reference timings for `preflab bench`, printed as one JSON object.

  envs --steps N     steps/s of each Gymnasium env that a built-in env ports (gym.make, random
                     actions sampled beforehand, reset at episode end); the point mazes are
                     gymnasium-robotics' PointMaze_*-v3
  gym --id ID --steps N --batch B
                     steps/s of B Gymnasium environments ID stepped in turn in one Python loop
                     (actions from a seeded rng beforehand, each env reset when its episode
                     ends): what preflab's worker does, without the worker
  h5py FILE --repeat K
                     best-of-K seconds to open a D4RL file and load every dataset into numpy
"""
import argparse
import json
import time
import warnings

GYM_IDS = {
    "pendulum": "Pendulum-v1",
    "mountain-car": "MountainCarContinuous-v0",
    "point-maze-umaze": "PointMaze_UMaze-v3",
    "point-maze-medium": "PointMaze_Medium-v3",
    "point-maze-large": "PointMaze_Large-v3",
    "point-maze-umaze-dense": "PointMaze_UMazeDense-v3",
    "point-maze-medium-dense": "PointMaze_MediumDense-v3",
    "point-maze-large-dense": "PointMaze_LargeDense-v3",
}


def bench_envs(steps):
    import gymnasium as gym
    import gymnasium_robotics
    import numpy as np
    gym.register_envs(gymnasium_robotics)
    out = {}
    for name, gid in GYM_IDS.items():
        env = gym.make(gid)
        env.reset(seed=0)
        env.action_space.seed(0)
        acts = np.stack([env.action_space.sample() for _ in range(1000)])
        t0 = time.perf_counter()
        for t in range(steps):
            _, _, term, trunc, _ = env.step(acts[t % 1000])
            if term or trunc:
                env.reset()
        dt = time.perf_counter() - t0
        out[name] = {"gym_id": gid, "steps": steps, "steps_per_s": steps / dt}
    return out


def bench_gym(gid, steps, batch):
    import gymnasium as gym
    import numpy as np
    envs = [gym.make(gid) for _ in range(batch)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    rng = np.random.default_rng(0)
    shape = envs[0].action_space.shape
    acts = rng.uniform(-1, 1, (1000, batch) + shape).astype(np.float32)
    rounds = max(1, steps // batch)
    seed = batch
    t0 = time.perf_counter()
    for t in range(rounds):
        for i, e in enumerate(envs):
            _, _, term, trunc, _ = e.step(acts[t % 1000, i])
            if term or trunc:
                e.reset(seed=seed)
                seed += 1
    dt = time.perf_counter() - t0
    return {"gym_id": gid, "batch": batch, "steps": rounds * batch, "steps_per_s": rounds * batch / dt}


def bench_h5py(path, repeat):
    import h5py
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        arrays = {}
        with h5py.File(path, "r") as f:
            f.visititems(lambda k, o: arrays.__setitem__(k, o[()]) if isinstance(o, h5py.Dataset) else None)
        best = min(best, time.perf_counter() - t0)
    return {"load_s": best, "datasets": len(arrays)}


def write_minari(folder, episodes, steps):
    """A Minari dataset as Minari writes one (h5py, one group per episode), `episodes`
    episodes of `steps` steps (obs 3, act 1), and h5py's own time to read every episode back."""
    import os
    import h5py
    import numpy as np
    data = os.path.join(folder, "data")
    os.makedirs(data, exist_ok=True)
    path = os.path.join(data, "main_data.hdf5")
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for e in range(episodes):
            g = f.create_group(f"episode_{e}")
            g.create_dataset("observations", data=rng.standard_normal((steps + 1, 3)).astype(np.float32))
            g.create_dataset("actions", data=rng.uniform(-1, 1, (steps, 1)).astype(np.float32))
            g.create_dataset("rewards", data=rng.standard_normal(steps))
            g.create_dataset("terminations", data=np.zeros(steps, dtype=bool))
            g.create_dataset("truncations", data=np.arange(steps) == steps - 1)
    with open(os.path.join(data, "metadata.json"), "w") as f:
        json.dump({"dataset_id": f"bench/minari-{episodes}-v0", "total_episodes": episodes}, f)
    t0 = time.perf_counter()
    rows = 0
    with h5py.File(path, "r") as f:
        for e in range(episodes):
            g = f[f"episode_{e}"]
            rows += len(g["actions"][()])
            for k in ("observations", "rewards", "terminations", "truncations"):
                g[k][()]
    return {"path": folder, "episodes": episodes, "rows": rows, "h5py_read_s": time.perf_counter() - t0}


def main():
    warnings.simplefilter("ignore")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("envs")
    e.add_argument("--steps", type=int, default=20000)
    g = sub.add_parser("gym")
    g.add_argument("--id", required=True)
    g.add_argument("--steps", type=int, default=5000)
    g.add_argument("--batch", type=int, default=1)
    m = sub.add_parser("minari")
    m.add_argument("folder")
    m.add_argument("--episodes", type=int, required=True)
    m.add_argument("--steps", type=int, default=1)
    h = sub.add_parser("h5py")
    h.add_argument("file")
    h.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    if args.cmd == "envs":
        res = bench_envs(args.steps)
    elif args.cmd == "gym":
        res = bench_gym(args.id, args.steps, args.batch)
    elif args.cmd == "minari":
        res = write_minari(args.folder, args.episodes, args.steps)
    else:
        res = bench_h5py(args.file, args.repeat)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

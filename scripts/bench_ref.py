#!/usr/bin/env python3
"""Reference timings for `preflab bench`, printed as one JSON object.

  envs --steps N     steps/s of each Gymnasium env that a built-in env ports (gym.make, random
                     actions sampled beforehand, reset at episode end); the point mazes are
                     gymnasium-robotics' PointMaze_*-v3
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


def main():
    warnings.simplefilter("ignore")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("envs")
    e.add_argument("--steps", type=int, default=20000)
    h = sub.add_parser("h5py")
    h.add_argument("file")
    h.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    res = bench_envs(args.steps) if args.cmd == "envs" else bench_h5py(args.file, args.repeat)
    print(json.dumps(res))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Write small datasets in the real layouts with the real writers, plus a manifest of what a
correct reader must find in them.

  d4rl_f32.hdf5   hopper-medium-v2 layout from gymnasium Hopper-v4 (h5py, gzip): float32,
                  bool terminals/timeouts, infos/qpos, infos/qvel, metadata/* scalars
  d4rl_f64.hdf5   the medium-replay variant: float64 and rewards shaped (N, 1)
  minari/         Minari datasets written by minari.create_dataset_from_buffers: Pendulum-v1,
                  and gymnasium-robotics PointMaze_UMaze-v3 (a Dict observation space)
  manifest.json   counts (D4RL's episode split and qlearning_dataset rule), sums, first rows

usage: make_fixtures.py --out DIR [--seed S]
"""
import argparse
import warnings
import json
import os
import shutil

import gymnasium as gym
import h5py
import numpy as np

KEYS = ["observations", "next_observations", "actions", "rewards", "terminals", "timeouts",
        "infos/qpos", "infos/qvel"]


def hopper_rows(rng, n):
    """D4RL-style rows from Hopper-v4 with noisy actions, so both terminals and timeouts occur."""
    env = gym.make("Hopper-v4", max_episode_steps=30)
    u = env.unwrapped
    d = {k: [] for k in KEYS}
    obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    while len(d["rewards"]) < n:
        a = np.clip(rng.normal(0, 0.5, 3), -1, 1)
        qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()  # the state BEFORE the step (D4RL)
        nobs, r, term, trunc, _ = env.step(a)
        for k, v in zip(KEYS, [obs, nobs, a, r, term, trunc and not term, qpos, qvel]):
            d[k].append(v)
        obs = nobs
        if term or trunc:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    return d


def expected(d):
    """What a D4RL reader must report: episodes split at terminals|timeouts (a trailing
    unfinished run counts), qlearning rows = rows 0..N-2 that are not timeouts."""
    term = np.asarray(d["terminals"], bool)
    tout = np.asarray(d["timeouts"], bool)
    n = len(term)
    ends = np.flatnonzero(term | tout)
    episodes = len(ends) + (1 if len(ends) == 0 or ends[-1] != n - 1 else 0)
    q = int(np.sum(~tout[: n - 1]))
    rew = np.asarray(d["rewards"], np.float64).ravel()
    starts = np.concatenate([[0], ends + 1])
    bounds = [(s, e) for s, e in zip(starts, list(ends + 1) + [n]) if e > s]
    returns = [float(rew[s:e].sum()) for s, e in bounds]
    obs = np.asarray(d["observations"], np.float64)
    return {"transitions": n, "episodes": episodes, "qlearning_rows": q,
            "obs_dim": obs.shape[1], "act_dim": np.asarray(d["actions"]).shape[1],
            "terminal_episodes": int(term.sum()), "timeout_episodes": int((tout & ~term).sum()),
            "return_min": min(returns), "return_max": max(returns),
            "return_mean": float(np.mean(returns)), "obs_sum": float(obs.sum()),
            "first_obs": [float(x) for x in obs[0]]}


def write_d4rl(path, d, dtype, rewards_2d):
    with h5py.File(path, "w") as f:
        for k in KEYS:
            v = np.asarray(d[k])
            if k in ("terminals", "timeouts"):
                v = v.astype(np.bool_)
            else:
                v = v.astype(dtype)
            if k == "rewards" and rewards_2d:
                v = v.reshape(-1, 1)
            f.create_dataset(k, data=v, compression="gzip")
        f["metadata/algorithm"] = np.bytes_("SAC")
        f["metadata/iteration"] = np.int32(1000000)


def write_minari(root, rng, episodes):
    os.environ["MINARI_DATASETS_PATH"] = root
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    env = gym.make("Pendulum-v1", max_episode_steps=16)
    bufs, lens, rets = [], [], []
    flat = {k: [] for k in ("observations", "next_observations", "rewards", "terminals", "timeouts")}
    firsts = []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        O, A, R, TE, TR = [o], [], [], [], []
        done = False
        while not done:
            a = rng.uniform(-2, 2, 1).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            O.append(o); A.append(a); R.append(r); TE.append(te); TR.append(tr)
            done = te or tr
        bufs.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(O), actions=np.array(A),
                                  rewards=R, terminations=TE, truncations=TR))
        if ep == 0:
            O0_last = O[-1]
        firsts.append([float(x) for x in O[0]])
        lens.append(len(A)); rets.append(float(np.sum(R)))
        flat["observations"].extend(O[:-1]); flat["next_observations"].extend(O[1:])
        flat["rewards"].extend(R); flat["terminals"].extend(TE)
        # preflab marks an episode end that has neither flag as a timeout.
        flat["timeouts"].extend(TR[:-1] + [TR[-1] or not TE[-1]])
    path = os.path.join(root, "test", "pendulum", "random-v0")
    if os.path.exists(path):
        shutil.rmtree(path)
    minari.create_dataset_from_buffers(
        dataset_id="test/pendulum/random-v0", buffer=bufs, env=env, algorithm_name="random",
        author="preflab", author_email="preflab@example.org", code_permalink="none",
        description="tiny fixture", data_format="hdf5")
    flat["actions"] = [[0.0]] * len(flat["rewards"])
    exp = expected(flat)
    return dict(exp, path="minari/test/pendulum/random-v0", dataset_id="test/pendulum/random-v0",
                next_obs_sum=float(np.sum(np.asarray(flat["next_observations"], np.float64))),
                first_episode_len=lens[0], first_episode_last_next_obs=[float(x) for x in O0_last],
                episode_first_obs=firsts)


def write_minari_dict(root, rng, episodes):
    """A Dict-observation dataset like Minari's D4RL/pointmaze ones."""
    os.environ["MINARI_DATASETS_PATH"] = root
    import gymnasium_robotics
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer
    gym.register_envs(gymnasium_robotics)
    env = gym.make("PointMaze_UMazeDense-v3", max_episode_steps=30)
    bufs, lens, rets = [], [], []
    for ep in range(episodes):
        o, _ = env.reset(seed=ep)
        O = {k: [v] for k, v in o.items()}
        A, R, TE, TR = [], [], [], []
        done = False
        while not done:
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            o, r, te, tr, _ = env.step(a)
            for k, v in o.items():
                O[k].append(v)
            A.append(a); R.append(r); TE.append(te); TR.append(tr)
            done = te or tr
        obs = {k: np.array(v) for k, v in O.items()}
        bufs.append(EpisodeBuffer(id=ep, seed=ep, observations=obs, actions=np.array(A),
                                  rewards=R, terminations=TE, truncations=TR))
        lens.append(len(A)); rets.append(float(np.sum(R)))
        if ep == 0:
            # gymnasium.spaces.flatten order: the Dict's (sorted) keys.
            first = np.concatenate([obs[k][0] for k in sorted(obs)])
    path = os.path.join(root, "test", "pointmaze", "umaze-v0")
    if os.path.exists(path):
        shutil.rmtree(path)
    minari.create_dataset_from_buffers(
        dataset_id="test/pointmaze/umaze-v0", buffer=bufs, env=env, algorithm_name="random",
        author="preflab", author_email="preflab@example.org", code_permalink="none",
        description="tiny dict-observation fixture", data_format="hdf5")
    return {"path": "minari/test/pointmaze/umaze-v0", "episodes": episodes,
            "transitions": int(sum(lens)), "qlearning_rows": int(sum(lens)) - episodes,
            "obs_dim": 8, "act_dim": 2, "return_min": min(rets), "return_max": max(rets),
            "return_mean": float(np.mean(rets)), "first_obs_flat": [float(x) for x in first],
            "observation_keys": "achieved_goal,desired_goal,observation"}


def main():
    warnings.simplefilter("ignore")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    args.out = os.path.abspath(args.out)  # minari resolves paths against its own root
    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    d = hopper_rows(rng, 400)
    write_d4rl(os.path.join(args.out, "d4rl_f32.hdf5"), d, np.float32, False)
    write_d4rl(os.path.join(args.out, "d4rl_f64.hdf5"), d, np.float64, True)
    exp = expected(d)
    manifest = {
        "seed": args.seed,
        "d4rl_f32": dict(exp, path="d4rl_f32.hdf5", float64=False),
        "d4rl_f64": dict(exp, path="d4rl_f64.hdf5", float64=True),
        # 12 episodes: episode_10 sorts before episode_2 by name, so order is tested too.
        "minari": write_minari(os.path.join(args.out, "minari"), rng, 12),
        "minari_dict": write_minari_dict(os.path.join(args.out, "minari"), rng, 3),
    }
    with open(os.path.join(args.out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    print(json.dumps({k: v.get("transitions") for k, v in manifest.items() if isinstance(v, dict)}))


if __name__ == "__main__":
    main()

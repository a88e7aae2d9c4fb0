"""Augmented Random Search (Mania, Guy & Recht 2018, "Simple random search provides a competitive
approach to reinforcement learning", Algorithm 2, V2-t) for a linear policy on a Gymnasium
MuJoCo task: a = clip(M (s - mu) / sigma, -1, 1), with mu and sigma the running statistics of
every state visited.

preflab's `dataset generate --env gym:Hopper-v4` uses the policy this script finds as its
expert controller (src/data/generate.rs, `HOPPER_LINEAR`), degraded by noise into medium and
mixed into medium-replay and medium-expert, as its scripted controllers for the built-in
environments are. Run it again to reproduce the weights:

    python scripts/ars_linear.py --env Hopper-v4 --iters 150 --seed 0

It prints the weights as Rust constants and the mean return of the final policy over 10
episodes (no noise).
"""

import argparse
import numpy as np
import gymnasium as gym


def rollout(env, M, mu, sd, seed, stats=None, horizon=1000, shift=0.0):
    s, _ = env.reset(seed=int(seed))
    total, n = 0.0, 0
    for _ in range(horizon):
        if stats is not None:
            stats[0] += 1
            stats[1] += s
            stats[2] += s * s
        a = np.clip(M @ ((s - mu) / sd), -1.0, 1.0)
        s, r, term, trunc, _ = env.step(a)
        total += r - shift
        n += 1
        if term or trunc:
            break
    return total, n


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v4")
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--directions", type=int, default=8)
    p.add_argument("--top", type=int, default=4)
    p.add_argument("--step", type=float, default=0.01)
    p.add_argument("--noise", type=float, default=0.025)
    p.add_argument("--shift", type=float, default=1.0, help="alive bonus subtracted in training")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    env = gym.make(a.env)
    rng = np.random.default_rng(a.seed)
    n_obs, n_act = env.observation_space.shape[0], env.action_space.shape[0]
    M = np.zeros((n_act, n_obs))
    mu, sd = np.zeros(n_obs), np.ones(n_obs)
    seen = [0, np.zeros(n_obs), np.zeros(n_obs)]  # count, sum, sum of squares
    ep = 0
    for it in range(a.iters):
        deltas = rng.standard_normal((a.directions, n_act, n_obs))
        plus, minus = np.zeros(a.directions), np.zeros(a.directions)
        for k in range(a.directions):
            seed = rng.integers(1 << 31)
            plus[k], _ = rollout(env, M + a.noise * deltas[k], mu, sd, seed, seen, shift=a.shift)
            minus[k], _ = rollout(env, M - a.noise * deltas[k], mu, sd, seed, seen, shift=a.shift)
            ep += 2
        order = np.argsort(-np.maximum(plus, minus))[: a.top]
        sigma_r = np.concatenate([plus[order], minus[order]]).std() + 1e-8
        step = sum((plus[k] - minus[k]) * deltas[k] for k in order)
        M = M + a.step / (a.top * sigma_r) * step
        mu = seen[1] / seen[0]
        sd = np.sqrt(np.maximum(seen[2] / seen[0] - mu * mu, 0.0)) + 1e-8
        if it % 10 == 9 or it == a.iters - 1:
            r = [rollout(env, M, mu, sd, 10_000 + i)[0] + 0 for i in range(3)]
            print(f"iter {it + 1} episodes {ep}: return {np.mean(r):.0f}", flush=True)
    final = [rollout(env, M, mu, sd, 20_000 + i) for i in range(10)]
    print(f"final over 10 episodes: return {np.mean([f[0] for f in final]):.1f}, length {np.mean([f[1] for f in final]):.0f}")
    fmt = lambda v: ", ".join(f"{x:.6e}" for x in v)
    print(f"// {a.env}, ARS V2-t, {a.iters} iterations, seed {a.seed}")
    print(f"const MU: [f64; {n_obs}] = [{fmt(mu)}];")
    print(f"const SD: [f64; {n_obs}] = [{fmt(sd)}];")
    print(f"const M: [[f64; {n_obs}]; {n_act}] = [")
    for row in M:
        print(f"    [{fmt(row)}],")
    print("];")


if __name__ == "__main__":
    main()

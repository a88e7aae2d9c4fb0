#!/usr/bin/env python3
"""Runs a preflab policy bundle outside preflab, with NumPy and the `safetensors` package
only, and replays an evaluation episode written by `preflab eval --mcap`: for every logged
step it rebuilds the policy's context from the logged observations and actions, computes the
action the bundle's networks choose, and compares it with the action preflab took.

Supports the bundles `preflab train` writes: `decision-transformer` (DTR / Pb-DT) and `mlp`
(TD3+BC / IQL). Under argmax selection the script makes the choice itself; under softmax the
draw is random, so it takes the logged step's return-to-go token (noise included) and Q, and
checks the candidate of the target whose history with that token gives that Q.

Usage: python scripts/bundle_forward.py --bundle RUN/policy --mcap DIR/episode-0000.mcap
Prints one JSON line: {"steps": N, "max_abs_diff": D, "algo": ...}.
"""

import argparse
import json
import math
import os

import numpy as np
from mcap.reader import make_reader
from safetensors.numpy import load_file


def linear(w, name, x):
    return x @ w[name + ".weight"] + w[name + ".bias"]


def layer_norm(w, name, x, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w[name + ".gamma"] + w[name + ".beta"]


def softmax(x, axis):
    x = x - x.max(axis=axis, keepdims=True)
    e = np.exp(x)
    return e / e.sum(axis=axis, keepdims=True)


def mish(x):
    return x * np.tanh(np.log1p(np.exp(-np.abs(x))) + np.maximum(x, 0))


def dt_forward(w, arch, rtg, s, a, t, mask):
    b, k, _ = s.shape
    d, h = arch["embed_dim"], arch["n_head"]
    dh = d // h
    eps = arch["layer_norm_eps"]
    te = w["embed_timestep.weight"][t]
    r = linear(w, "embed_return", rtg) + te
    st = linear(w, "embed_state", s) + te
    ac = linear(w, "embed_action", a) + te
    x = np.stack([r, st, ac], axis=2).reshape(b, 3 * k, d)
    x = layer_norm(w, "embed_ln", x, eps)
    l = 3 * k
    causal = np.triu(np.ones((l, l), bool), 1)
    keymask = np.repeat(mask, 3, axis=1) == 0
    bias = (np.where(causal, -1e4, 0.0)[None, None] + np.where(keymask, -1e4, 0.0)[:, None, None, :]).astype(np.float32)
    for i in range(arch["n_layer"]):
        p = f"blocks.{i}"
        y = layer_norm(w, p + ".ln_1", x, eps)
        qkv = linear(w, p + ".attn.c_attn", y).reshape(b, l, 3, h, dh)
        q, kk, v = (qkv[:, :, j].transpose(0, 2, 1, 3) for j in range(3))
        att = softmax(q @ kk.transpose(0, 1, 3, 2) / math.sqrt(dh) + bias, -1)
        y = (att @ v).transpose(0, 2, 1, 3).reshape(b, l, d)
        x = x + linear(w, p + ".attn.c_proj", y)
        y = layer_norm(w, p + ".ln_2", x, eps)
        x = x + linear(w, p + ".mlp.c_proj", np.maximum(linear(w, p + ".mlp.c_fc", y), 0))
    x = layer_norm(w, "ln_f", x, eps).reshape(b, k, 3, d)
    return np.tanh(linear(w, "predict_action", x[:, :, 1]))


def mlp_forward(w, prefix, x, depth, activation, tanh_out):
    for j in range(depth):
        x = linear(w, f"{prefix}layers.{j}", x)
        x = mish(x) if activation == "mish" else np.maximum(x, 0)
    y = linear(w, prefix + "out", x)
    return np.tanh(y) if tanh_out else y


def min_q(w, shape, sa):
    q1 = mlp_forward(w, "q1.", sa, shape["depth"], shape["activation"], False)
    q2 = mlp_forward(w, "q2.", sa, shape["depth"], shape["activation"], False)
    return np.minimum(q1, q2)[:, 0]


def to_unit(scale, a):
    if scale is None:
        return a
    lo, hi = np.array(scale["low"], np.float32), np.array(scale["high"], np.float32)
    return 2 * (a - lo) / (hi - lo) - 1


def from_unit(scale, u):
    if scale is None:
        return u
    lo, hi = np.array(scale["low"], np.float32), np.array(scale["high"], np.float32)
    return lo + (u + 1) * 0.5 * (hi - lo)


class DtPolicy:
    def __init__(self, bundle, spec):
        self.w = load_file(os.path.join(bundle, "actor.safetensors"))
        self.critic = spec["critic"]
        self.cw = load_file(os.path.join(bundle, "critic.safetensors")) if self.critic else None
        self.arch, self.inf = spec["architecture"], spec["inference"]
        self.softmax = bool(self.critic) and self.inf["selection"] == "softmax"
        inf = self.inf
        self.mean, self.std = np.array(inf["state_mean"], np.float32), np.array(inf["state_std"], np.float32)
        self.states, self.actions = [], []
        self.r0 = [np.float32(c * inf["max_return"] / inf["rtg_scale"]) for c in inf["rtg_multipliers"]]
        self.rtgs = [[r] for r in self.r0]

    def act(self, obs, taken=None, logged=None):
        inf, arch = self.inf, self.arch
        self.states.append((np.array(obs, np.float32) - self.mean) / self.std)
        self.actions.append(np.zeros(arch["act_dim"], np.float32))
        t, k = len(self.states), inf["context_len"]
        real = min(t, k)
        pad = k - real
        o, a = arch["obs_dim"], arch["act_dim"]
        s = np.zeros((k, o), np.float32)
        ac = np.zeros((k, a), np.float32)
        ts = np.zeros(k, np.int64)
        mask = np.zeros(k, np.float32)
        for j in range(real):
            i = t - real + j
            s[pad + j], ac[pad + j] = self.states[i], self.actions[i]
            ts[pad + j] = min(i, inf["max_ep_len"] - 1)
            mask[pad + j] = 1
        n = len(self.rtgs)
        rtg = np.zeros((n, k, 1), np.float32)
        for i, hist in enumerate(self.rtgs):
            rtg[i, pad:, 0] = hist[len(hist) - real:]
        if self.softmax:
            # The sampled row's current token, as logged (its unscaled target, noise included).
            rtg[:, k - 1, 0] = np.float32(logged["rtg"] / inf["rtg_scale"])
        rep = lambda x: np.repeat(x[None], n, axis=0)
        cand = dt_forward(self.w, arch, rtg, rep(s), rep(ac), rep(ts), rep(mask))[:, k - 1]
        chosen = 0
        if self.softmax:
            q = min_q(self.cw, self.critic, np.concatenate([rep(self.states[-1]), cand], 1))
            gap = np.abs(q - logged["q"])
            chosen = int(np.argmin(gap))
            # Targets whose candidates score the logged Q within float32 noise (an untrained
            # critic barely tells them apart): the one nearest the action preflab took.
            tied = np.flatnonzero(gap <= 1e-5 * (1 + abs(logged["q"])))
            if taken is not None and len(tied) > 1:
                u = to_unit(inf["action_scale"], np.array(taken, np.float32))
                chosen = int(tied[np.argmin(np.abs(cand[tied] - u).max(axis=1))])
        elif self.critic:
            q = min_q(self.cw, self.critic, np.concatenate([rep(self.states[-1]), cand], 1))
            chosen = int(np.argmax(q))
            # Candidates whose Q ties the best within float32 noise may be chosen either way:
            # take the one nearest the action preflab took among those.
            tied = np.flatnonzero(q >= q.max() - 1e-5 * (1 + abs(q.max())))
            if taken is not None and len(tied) > 1:
                u = to_unit(inf["action_scale"], np.array(taken, np.float32))
                chosen = int(tied[np.argmin(np.abs(cand[tied] - u).max(axis=1))])
        unit = cand[chosen].astype(np.float32)
        self.actions[-1] = unit
        for i, hist in enumerate(self.rtgs):
            hist.append(np.float32(hist[-1] - np.float32(self.r0[i] / inf["rtg_decrement_steps"])))
        return from_unit(inf["action_scale"], unit)

    def taken(self, action):
        """Teacher forcing: the context holds the action preflab took, so each step checks
        one decision instead of compounding float differences along the episode."""
        self.actions[-1] = to_unit(self.inf["action_scale"], np.array(action, np.float32)).astype(np.float32)


class MlpPolicy:
    def __init__(self, bundle, spec):
        self.w = load_file(os.path.join(bundle, "actor.safetensors"))
        self.spec = spec

    def act(self, obs, taken=None, logged=None):
        n = self.spec["state_norm"]
        s = (np.array(obs, np.float32) - np.array(n["mean"], np.float32)) / np.array(n["std"], np.float32)
        a = self.spec["actor"]
        u = mlp_forward(self.w, "", s[None], a["depth"], a["activation"], a["tanh_out"])[0]
        return from_unit(self.spec["action_scale"], u)

    def taken(self, action):
        pass


def main():
    ap = argparse.ArgumentParser(
        description="Replay a preflab evaluation episode through a policy bundle with NumPy only, "
        "and print how far the bundle's actions are from the ones preflab took.",
        epilog='Prints one JSON line: {"steps": N, "max_abs_diff": D, "algo": ...}.',
    )
    ap.add_argument(
        "--bundle",
        required=True,
        help="the bundle's folder: a downloaded bundle .tar unpacked, or a run's policy/ folder "
        "(it holds policy.json and the .safetensors weights)",
    )
    ap.add_argument(
        "--mcap",
        required=True,
        help="one episode of an evaluation of that policy: an episode-NNNN.mcap file from "
        "`preflab eval --mcap DIR` or from the evaluation's MCAP download (its observations, "
        "actions, return-to-go tokens and Q are replayed step by step)",
    )
    args = ap.parse_args()
    with open(os.path.join(args.bundle, "policy.json")) as f:
        bundle = json.load(f)
    spec = bundle["policy"]
    policy = DtPolicy(args.bundle, spec) if spec["kind"] == "decision-transformer" else MlpPolicy(args.bundle, spec)
    worst, steps = 0.0, 0
    with open(args.mcap, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=["/rollout/step"]):
            step = json.loads(message.data)
            ours = policy.act(step["observation"], step["action"], step)
            theirs = np.array(step["action"], np.float64)
            # preflab clips to the action box before stepping.
            worst = max(worst, float(np.abs(ours - theirs).max()))
            policy.taken(step["action"])
            steps += 1
    print(json.dumps({"steps": steps, "max_abs_diff": worst, "algo": bundle["algo"]}))


if __name__ == "__main__":
    main()

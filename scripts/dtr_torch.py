#!/usr/bin/env python3
"""A PyTorch port of the authors' DTR code (TU2021/DTR @ 5993fdc9, described in
shared/reference/dtr-spec.md sections 7-11), to produce parity fixtures for preflab.

Ported from the authors' files, not from preflab: the statistics and `get_batch` of
`experiment.py` (state mean/std, max return, length-proportional path sampling, windows
left-padded, returns-to-go by reverse cumulative sum), `ql_trainer.py`'s step (the k-reward
targets laid out by each window's mask, Adam with coupled L2, `clip_grad_norm_`,
`CosineAnnealingLR` stepped once per iteration, the linear eta coefficient, EMA and Polyak
targets) and `get_action`'s candidates (targets repeated consecutively, noise on every row
past the first `bs`, min(Q1', Q2'), the multinomial draw). The networks are the authors'
(Decision Transformer on kzl's GPT-2 with Conv1D layers, twin Mish critics).

What both sides share are the random draws, given by preflab (`cargo test --release --test
dtr_parity write_parity_inputs -- --ignored` with PREFLAB_PARITY_DIR set): the initial
weights, each sample's (trajectory, start) pair, the dropout masks (drawn here from the
seeds preflab gives, by preflab's documented SplitMix64 rule), the Q-head coin
(`q_head_first`, the code's `np.random.uniform() > 0.5`), and at inference the normals of
the noisy rows and the uniform of the softmax draw. It writes next to the inputs:

  expected/batches.json    the port's batch of every step; expected/data.json its statistics
  expected.json            per step: lr, eta, n-step targets y, the four losses, grad norms
  expected/*.safetensors   step 1 gradients before and after clipping, weights after every step
  inference_expected.json  per inference step: every candidate's return token, the targets,
                           every min(Q1', Q2'), the chosen row and its action

Usage: python scripts/dtr_torch.py --parity tests/fixtures/dtr_parity
       python scripts/dtr_torch.py --bench --embed 256 --layers 4 --k 20 --batch 256 --steps 5
       (times the same step with dropout 0.1 on 2 threads; `preflab bench dtr` runs it)
"""

import argparse
import json
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.numpy import save_file

MASK64 = (1 << 64) - 1


def splitmix64(x):
    x = (x + 0x9E3779B97F4A7C15) & MASK64
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def q_head_first(seed, step):
    """preflab's head choice: the top bit of splitmix64(seed ^ step * golden)."""
    return (splitmix64(seed ^ ((step * 0x9E3779B97F4A7C15) & MASK64)) >> 63) == 1


def mask_values(n, p, seed, call):
    """preflab's dropout mask (src/nn/dropout.rs): per 65536-element chunk c a SplitMix64
    stream from seed ^ call*C1 ^ c*C2, warmed by one draw; each word gives four 16-bit
    uniforms u, and an element is dropped when u < round(p * 65536), else scaled 1/(1-p)."""
    G, C1, C2 = 0x9E3779B97F4A7C15, 0xD1B54A32D192ED03, 0x8CB92BA72F3D8DD7
    threshold = int(math.floor(p * 65536.0 + 0.5))
    scale = np.float32(1.0 / (1.0 - p))
    out = np.empty(n, np.float32)
    chunk = 1 << 16
    with np.errstate(over="ignore"):
        for c in range((n + chunk - 1) // chunk):
            m = min(chunk, n - c * chunk)
            state0 = (seed ^ ((call * C1) & MASK64) ^ ((c * C2) & MASK64)) & MASK64
            quads = (m + 3) // 4
            z = np.uint64(state0) + np.arange(2, quads + 2, dtype=np.uint64) * np.uint64(G)
            z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            z = z ^ (z >> np.uint64(31))
            lanes = (z[:, None] >> (np.arange(4, dtype=np.uint64) * np.uint64(16))) & np.uint64(0xFFFF)
            u = lanes.reshape(-1)[:m]
            out[c * chunk: c * chunk + m] = np.where(u < threshold, np.float32(0.0), scale)
    return out


class PreflabDropout:
    """Dropout with preflab's masks: call i of a forward pass uses mask_values(.., seed, i)."""

    def __init__(self, p, seed):
        self.p, self.seed, self.calls = p, seed, 0

    def __call__(self, x):
        mask = mask_values(x.numel(), self.p, self.seed, self.calls)
        self.calls += 1
        return x * torch.from_numpy(mask).reshape(x.shape)

    def __bool__(self):
        return True


class Conv1D(nn.Module):
    """GPT-2's Conv1D: y = x @ W + b with W stored [in, out]."""

    def __init__(self, nx, nf):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(nx, nf) * 0.02)
        self.bias = nn.Parameter(torch.zeros(nf))

    def forward(self, x):
        return x @ self.weight + self.bias


class Block(nn.Module):
    def __init__(self, d, h, inner, eps, p=0.0):
        super().__init__()
        self.h = h
        self.attn_drop, self.resid_drop, self.mlp_drop = nn.Dropout(p), nn.Dropout(p), nn.Dropout(p)
        self.ln_1 = nn.LayerNorm(d, eps=eps)
        self.c_attn = Conv1D(d, 3 * d)
        self.attn_proj = Conv1D(d, d)
        self.ln_2 = nn.LayerNorm(d, eps=eps)
        self.c_fc = Conv1D(d, inner)
        self.mlp_proj = Conv1D(inner, d)

    def forward(self, x, attention_mask, drop=None):
        attn_drop, resid_drop, mlp_drop = (drop, drop, drop) if drop else (self.attn_drop, self.resid_drop, self.mlp_drop)
        b, l, d = x.shape
        h = self.ln_1(x)
        q, k, v = self.c_attn(h).split(d, dim=2)
        split = lambda t: t.view(b, l, self.h, d // self.h).permute(0, 2, 1, 3)
        q, k, v = split(q), split(k), split(v)
        w = q @ k.transpose(-1, -2) / math.sqrt(d // self.h)
        causal = torch.tril(torch.ones(l, l, dtype=torch.bool)).view(1, 1, l, l)
        # HF GPT-2: replace future scores by masked_bias = -1e4, then add the padding mask.
        w = torch.where(causal, w, torch.tensor(-1e4))
        w = w + attention_mask
        w = attn_drop(F.softmax(w, dim=-1))
        a = (w @ v).permute(0, 2, 1, 3).reshape(b, l, d)
        x = x + resid_drop(self.attn_proj(a))
        x = x + mlp_drop(self.mlp_proj(F.relu(self.c_fc(self.ln_2(x)))))
        return x


class DecisionTransformer(nn.Module):
    def __init__(self, obs, act, d, layers, heads, inner, max_ep_len, eps=1e-5, p=0.0):
        super().__init__()
        self.d = d
        self.embd_drop = nn.Dropout(p)
        self.embed_timestep = nn.Embedding(max_ep_len, d)
        self.embed_return = nn.Linear(1, d)
        self.embed_state = nn.Linear(obs, d)
        self.embed_action = nn.Linear(act, d)
        self.embed_ln = nn.LayerNorm(d, eps=eps)
        self.blocks = nn.ModuleList([Block(d, heads, inner, eps, p) for _ in range(layers)])
        self.ln_f = nn.LayerNorm(d, eps=eps)
        self.predict_action = nn.Linear(d, act)

    def forward(self, states, actions, rtg, timesteps, mask, drop=None):
        b, k, _ = states.shape
        t = self.embed_timestep(timesteps)
        s = self.embed_state(states) + t
        a = self.embed_action(actions) + t
        r = self.embed_return(rtg) + t
        x = torch.stack((r, s, a), dim=1).permute(0, 2, 1, 3).reshape(b, 3 * k, self.d)
        x = (drop or self.embd_drop)(self.embed_ln(x))
        m = torch.stack((mask, mask, mask), dim=1).permute(0, 2, 1).reshape(b, 3 * k)
        attention_mask = (1.0 - m[:, None, None, :]) * -10000.0
        for blk in self.blocks:
            x = blk(x, attention_mask, drop)
        x = self.ln_f(x).reshape(b, k, 3, self.d).permute(0, 2, 1, 3)
        return torch.tanh(self.predict_action(x[:, 1]))


class Q(nn.Module):
    def __init__(self, inp, hidden, depth):
        super().__init__()
        dims = [inp] + [hidden] * depth
        self.layers = nn.ModuleList([nn.Linear(dims[i], dims[i + 1]) for i in range(depth)])
        self.out = nn.Linear(hidden, 1)

    def forward(self, x):
        for layer in self.layers:
            x = F.mish(layer(x))
        return self.out(x)


class Critic(nn.Module):
    def __init__(self, inp, hidden, depth):
        super().__init__()
        self.q1 = Q(inp, hidden, depth)
        self.q2 = Q(inp, hidden, depth)


def dt_names(model):
    """preflab name -> torch tensor view in preflab's layout (Linear weights transposed)."""
    out = {}
    out["embed_timestep.weight"] = model.embed_timestep.weight
    for name in ["embed_return", "embed_state", "embed_action", "predict_action"]:
        lin = getattr(model, name)
        out[f"{name}.weight"] = lin.weight.T
        out[f"{name}.bias"] = lin.bias
    for name in ["embed_ln", "ln_f"]:
        ln = getattr(model, name)
        out[f"{name}.gamma"] = ln.weight
        out[f"{name}.beta"] = ln.bias
    for i, blk in enumerate(model.blocks):
        p = f"blocks.{i}"
        for ln in ["ln_1", "ln_2"]:
            out[f"{p}.{ln}.gamma"] = getattr(blk, ln).weight
            out[f"{p}.{ln}.beta"] = getattr(blk, ln).bias
        for ours, theirs in [("attn.c_attn", "c_attn"), ("attn.c_proj", "attn_proj"), ("mlp.c_fc", "c_fc"), ("mlp.c_proj", "mlp_proj")]:
            conv = getattr(blk, theirs)
            out[f"{p}.{ours}.weight"] = conv.weight
            out[f"{p}.{ours}.bias"] = conv.bias
    return out


def critic_names(critic):
    out = {}
    for head in ["q1", "q2"]:
        q = getattr(critic, head)
        for j, layer in enumerate(q.layers):
            out[f"{head}.layers.{j}.weight"] = layer.weight.T
            out[f"{head}.layers.{j}.bias"] = layer.bias
        out[f"{head}.out.weight"] = q.out.weight.T
        out[f"{head}.out.bias"] = q.out.bias
    return out


def values(named):
    return {k: v.detach().contiguous().numpy().astype(np.float32) for k, v in named.items()}


def layout_grads(module, names_fn):
    """Build the name -> grad map by mapping each parameter's .grad through names_fn's layout."""
    params = dict(module.named_parameters())
    saved = {n: p.data.clone() for n, p in params.items()}
    for n, p in params.items():
        p.data = p.grad.clone() if p.grad is not None else torch.zeros_like(p)
    g = values(names_fn(module))
    for n, p in params.items():
        p.data = saved[n]
    return g


def load_named(names, path):
    """Copies a preflab safetensors file into the tensors `names` maps (views included)."""
    from safetensors.numpy import load_file

    saved = load_file(path)
    assert sorted(saved) == sorted(names), (path, sorted(set(saved) ^ set(names)))
    with torch.no_grad():
        for n, view in names.items():
            view.copy_(torch.from_numpy(saved[n]).reshape(view.shape))


# --- The authors' batch sampler (DTR experiment.py: the statistics before get_batch, get_batch) ---


def reverse_cumsum(x):
    """experiment.py's discount_cumsum with gamma 1: out[t] = x[t] + out[t + 1], in x's dtype."""
    out = np.zeros_like(x)
    out[-1] = x[-1]
    for t in range(len(x) - 2, -1, -1):
        out[t] = x[t] + out[t + 1]
    return out


class Sampler:
    """What experiment.py computes over the trajectory list before training, and its
    get_batch. The random draws (a trajectory per sample, then `si`) are given: preflab's
    (trajectory, start) pairs, so both sides build the same windows from one draw."""

    def __init__(self, trajectories, K, scale, max_ep_len):
        self.trajs = trajectories
        self.K, self.scale, self.max_ep_len = K, scale, max_ep_len
        states = np.concatenate([t["observations"] for t in trajectories], axis=0)
        self.state_mean = np.mean(states, axis=0)
        self.state_std = np.std(states, axis=0) + 1e-6
        lens = np.array([len(t["observations"]) for t in trajectories])
        returns = np.array([t["rewards"].sum() for t in trajectories])
        self.max_return = float(np.max(returns))
        # pct_traj = 1: every trajectory, sampled in proportion to its length (by sorted rank
        # in the code; here mapped back to each trajectory's own index).
        order = np.argsort(returns)
        p_sorted = lens[order] / lens[order].sum()
        self.p_sample = np.zeros(len(trajectories))
        self.p_sample[order] = p_sorted

    def get_batch(self, draws):
        K, o = self.K, self.state_mean.shape[0]
        out = {k: [] for k in ["s", "a", "r", "d", "rtg", "timesteps", "mask"]}
        for idx, si in draws:
            traj = self.trajs[idx]
            s = traj["observations"][si:si + K]
            tlen = s.shape[0]
            a = traj["actions"][si:si + K]
            r = traj["rewards"][si:si + K]
            d = traj["terminals"][si:si + K].astype(np.float32)
            ts = np.arange(si, si + tlen)
            ts[ts >= self.max_ep_len] = self.max_ep_len - 1
            rtg = reverse_cumsum(traj["rewards"][si:])[: tlen + 1]
            if rtg.shape[0] <= tlen:
                rtg = np.concatenate([rtg, np.zeros(1, rtg.dtype)])
            pad = K - tlen
            s = (np.concatenate([np.zeros((pad, o)), s]) - self.state_mean) / self.state_std
            out["s"].append(s)
            out["a"].append(np.concatenate([np.zeros((pad, a.shape[1])), a]))
            out["r"].append(np.concatenate([np.zeros(pad), r]))
            out["d"].append(np.concatenate([np.ones(pad), d]))
            out["rtg"].append(np.concatenate([np.zeros(pad), rtg]) / self.scale)
            out["timesteps"].append(np.concatenate([np.zeros(pad, np.int64), ts]))
            out["mask"].append(np.concatenate([np.zeros(pad), np.ones(tlen)]))
        f = lambda k: torch.tensor(np.stack(out[k]), dtype=torch.float32)
        return dict(s=f("s"), a=f("a"), r=f("r"), d=f("d"), rtg=f("rtg")[..., None],
                    t=torch.tensor(np.stack(out["timesteps"]), dtype=torch.int64), mask=f("mask"))


def batch_json(x):
    """A batch in preflab's `Batch` layout (row-major), for the comparison."""
    b, k, o = x["s"].shape
    flat = lambda v: v.reshape(-1).tolist()
    return dict(batch=b, k=k, obs_dim=o, act_dim=x["a"].shape[2], states=flat(x["s"]), actions=flat(x["a"]),
                rewards=flat(x["r"]), dones=flat(x["d"]), returns_to_go=flat(x["rtg"]),
                timesteps=flat(x["t"]), mask=flat(x["mask"]))


# --- The authors' training step (ql_trainer.py::Trainer.train_step, --k_rewards --use_discount) ---


def k_reward_targets(rewards, dones, mask, q_next, gamma):
    """The n-step targets as the code builds them: discounts laid out by each window's real
    length L (mask.sum), the reversed cumulative sum, then the bootstrap term discounted by
    gamma^(T-1-i) at real positions. rewards [B, T] (last already zeroed), q_next [B]."""
    B, T = rewards.shape
    L = mask.sum(dim=1).long()
    f = lambda parts: torch.stack([torch.cat(p).float() for p in parts])
    e1 = f([[l - 1 - torch.arange(l), torch.zeros(T - l)] for l in L])
    k_rewards = torch.cumsum(rewards.flip(dims=[1]) * gamma ** e1, dim=1).flip(dims=[1])
    e2 = f([[torch.zeros(T - l), torch.arange(l)] for l in L])
    k_rewards = k_rewards / gamma ** e2
    e3 = f([[torch.zeros(T - l), l - 1 - torch.arange(l)] for l in L])
    not_done = 1 - dones[:, -1:]
    return k_rewards + not_done * gamma ** e3 * q_next[:, None]


def linear_decay_coefficient(step, max_steps, initial=0.0, final=1.0):
    """ql_trainer.py's eta coefficient: initial − (initial − final)/max_steps · step."""
    return initial - (initial - final) / max_steps * step


def parity(d):
    """Writes the expected values for preflab's parity inputs in `d` (see the module doc)."""
    with open(os.path.join(d, "inputs.json")) as f:
        inputs = json.load(f)
    with open(os.path.join(d, "trajectories.json")) as f:
        trajectories = [
            {k: np.array(v, np.float32) if k != "terminals" else np.array(v, bool) for k, v in t.items()}
            for t in json.load(f)
        ]
    cfg = inputs["config"]
    K = cfg["context_len"]
    sampler = Sampler(trajectories, K, cfg["rtg_scale"], cfg["max_ep_len"])
    O, A = sampler.state_mean.shape[0], trajectories[0]["actions"].shape[1]
    mk = lambda: DecisionTransformer(O, A, cfg["embed_dim"], cfg["n_layer"], cfg["n_head"], cfg["n_inner"], cfg["max_ep_len"])
    actor, ema = mk(), mk()
    critic, critic_t = Critic(O + A, cfg["critic_hidden"], cfg["critic_depth"]), Critic(O + A, cfg["critic_hidden"], cfg["critic_depth"])
    for m, name, fn in [(actor, "actor", dt_names), (ema, "actor_target", dt_names), (critic, "critic", critic_names), (critic_t, "critic_target", critic_names)]:
        load_named(fn(m), os.path.join(d, "weights", name + ".safetensors"))
    initial_actor = {k: v.detach().clone() for k, v in actor.state_dict().items()}
    initial_critic_t = {k: v.detach().clone() for k, v in critic_t.state_dict().items()}
    for m in [ema, critic_t]:
        for p in m.parameters():
            p.requires_grad_(False)
    # The optimizers and schedules of ql_trainer.py: Adam with coupled L2, CosineAnnealingLR
    # over max_iters iterations, stepped once per iteration of num_steps_per_iter steps.
    assert cfg["lr_decay"] and cfg["steps"] % cfg["lr_stages"] == 0
    max_iters, per_iter = cfg["lr_stages"], cfg["steps"] // cfg["lr_stages"]
    a_opt = torch.optim.Adam(actor.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    c_opt = torch.optim.Adam(critic.parameters(), lr=cfg["critic_lr"], weight_decay=cfg["critic_weight_decay"])
    a_sched = torch.optim.lr_scheduler.CosineAnnealingLR(a_opt, T_max=max_iters, eta_min=cfg["lr_min"])
    c_sched = torch.optim.lr_scheduler.CosineAnnealingLR(c_opt, T_max=max_iters, eta_min=cfg["lr_min"])
    start = inputs["start_step"]
    for _ in range(start // per_iter):
        a_opt.step(), c_opt.step()  # no gradients: only silences the scheduler's order warning
        a_sched.step(), c_sched.step()
    gamma, T, p_drop = cfg["discount"], K, cfg["dropout"]
    os.makedirs(os.path.join(d, "expected"), exist_ok=True)
    expected, batches = [], []
    for n, meta in enumerate(inputs["steps"]):
        step = meta["step"]
        assert step == start + n
        if n > 0 and step % per_iter == 0:
            a_sched.step(), c_sched.step()
        x = sampler.get_batch(meta["starts"])
        batches.append(batch_json(x))
        lr, critic_lr = a_opt.param_groups[0]["lr"], c_opt.param_groups[0]["lr"]
        # 10.1 critic, bootstrapped by the EMA actor in train mode (dropout on, its own masks).
        sa = torch.cat([x["s"], x["a"]], -1)
        q1, q2 = critic.q1(sa)[..., 0], critic.q2(sa)[..., 0]
        with torch.no_grad():
            tdrop = PreflabDropout(p_drop, int(meta["dropout_target"])) if cfg["ema_dropout"] and p_drop > 0 else None
            a_boot = ema(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"], tdrop)[:, T - 1]
            sl = torch.cat([x["s"][:, T - 1], a_boot], -1)
            qn = torch.min(critic_t.q1(sl), critic_t.q2(sl))[:, 0]
            r = x["r"].clone()
            if cfg["drop_last_reward_on_terminal"]:
                r[:, T - 1] = 0
            y = k_reward_targets(r, x["d"], x["mask"], qn, gamma)
        cm = x["mask"][:, : T - 1] > 0
        critic_loss = F.mse_loss(q1[:, : T - 1][cm], y[:, : T - 1][cm]) + F.mse_loss(q2[:, : T - 1][cm], y[:, : T - 1][cm])
        c_opt.zero_grad()
        critic_loss.backward()
        critic_grads = layout_grads(critic, critic_names)
        critic_norm = float(torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg["grad_norm"]))
        critic_clipped = layout_grads(critic, critic_names)
        c_opt.step()
        # 10.2 actor, dropout on with preflab's masks of this step.
        adrop = PreflabDropout(p_drop, int(meta["dropout_actor"])) if p_drop > 0 else None
        pred = actor(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"], adrop)
        m = x["mask"] > 0
        bc = F.mse_loss(pred[m], x["a"][m])
        sp = torch.cat([x["s"], pred], -1)
        q1p, q2p = critic.q1(sp)[..., 0][m], critic.q2(sp)[..., 0][m]
        if meta["head_first"]:
            q_loss = -q1p.mean() / q2p.abs().mean().detach()
        else:
            q_loss = -q2p.mean() / q1p.abs().mean().detach()
        eta = cfg["eta_max"] * linear_decay_coefficient(step, max_iters * per_iter)
        actor_loss = cfg["eta2"] * bc + eta * q_loss
        a_opt.zero_grad()
        critic.zero_grad()
        actor_loss.backward()
        actor_grads = layout_grads(actor, dt_names)
        actor_norm = float(torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg["grad_norm"]))
        actor_clipped = layout_grads(actor, dt_names)
        a_opt.step()
        # 10.3 targets.
        with torch.no_grad():
            if step > cfg["ema_start"] and step % cfg["ema_every"] == 0:
                for pe, pa in zip(ema.parameters(), actor.parameters()):
                    pe.mul_(cfg["ema_decay"]).add_(pa, alpha=1 - cfg["ema_decay"])
            for pt, pc in zip(critic_t.parameters(), critic.parameters()):
                pt.mul_(1 - cfg["tau"]).add_(pc, alpha=cfg["tau"])
        expected.append(dict(
            step=step, lr=lr, critic_lr=critic_lr, eta=eta, head_first=bool(meta["head_first"]),
            y=y.reshape(-1).tolist(), critic=critic_loss.item(), bc=bc.item(), q=q_loss.item(), actor=actor_loss.item(),
            actor_grad_norm=actor_norm, critic_grad_norm=critic_norm,
        ))
        tag = f"step{n + 1}"
        if n == 0:
            save_file(actor_grads, os.path.join(d, "expected/actor_grads.safetensors"))
            save_file(critic_grads, os.path.join(d, "expected/critic_grads.safetensors"))
            save_file(actor_clipped, os.path.join(d, "expected/actor_grads_clipped.safetensors"))
            save_file(critic_clipped, os.path.join(d, "expected/critic_grads_clipped.safetensors"))
        save_file(values(dt_names(actor)), os.path.join(d, f"expected/actor_{tag}.safetensors"))
        save_file(values(dt_names(ema)), os.path.join(d, f"expected/actor_target_{tag}.safetensors"))
        save_file(values(critic_names(critic)), os.path.join(d, f"expected/critic_{tag}.safetensors"))
        save_file(values(critic_names(critic_t)), os.path.join(d, f"expected/critic_target_{tag}.safetensors"))
    with open(os.path.join(d, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)
    with open(os.path.join(d, "expected/batches.json"), "w") as f:
        json.dump(batches, f)
    with open(os.path.join(d, "expected/data.json"), "w") as f:
        json.dump(dict(state_mean=sampler.state_mean.tolist(), state_std=sampler.state_std.tolist(),
                       max_return=sampler.max_return, p_sample=sampler.p_sample.tolist(), torch=torch.__version__), f, indent=1)
    # Inference from the initial actor (dropout off) and the initial target critics.
    actor.load_state_dict(initial_actor)
    critic_t.load_state_dict(initial_critic_t)
    actor.eval()
    with open(os.path.join(d, "inference.json")) as f:
        cases = json.load(f)
    result = [dict(name=c["name"], decisions=infer(actor, critic_t, sampler, c)) for c in cases]
    with open(os.path.join(d, "inference_expected.json"), "w") as f:
        json.dump(result, f, indent=1)


# --- The authors' inference (evaluate_episodes.py::evaluate_episode_rtg, ql_DT.py::get_action) ---


def rtg_target(rule, c, r_max):
    """experiment.py's targets c * max_return ("multiple"); preflab's "signed" option keeps
    them above a negative max_return."""
    return c * r_max if rule == "multiple" else r_max + (c - 1.0) * abs(r_max)


def infer(actor, critic_t, sampler, case):
    """One episode of get_action calls on the case's observations. `bs` targets, each
    repeated `copies` times consecutively (the code: 50 // bs), noise N(0, 1) * sigma on the
    current return token of every row from `bs` on, min(Q1', Q2') of each candidate, then
    argmax (the paper) or a draw from softmax(Q) (the code's multinomial): the shared draws
    are the normals and one uniform u per step, the index the first whose cumulative
    probability exceeds u. The targets fall by R0 / rtg_decrement_steps after each step."""
    K, scale, dec = case["context_len"], case["rtg_scale"], case["rtg_decrement_steps"]
    mean = torch.tensor(sampler.state_mean, dtype=torch.float32)
    std = torch.tensor(sampler.state_std, dtype=torch.float32)
    r_max = sampler.max_return if case["max_return"] is None else case["max_return"]
    mults = case["rtg_multipliers"]
    bs = len(mults)
    copies = case["copies_per_target"] if case["selection"] == "softmax" else 1
    rows = bs * copies
    ep_return = torch.tensor([rtg_target(case["rtg_rule"], c, r_max) / scale for c in mults], dtype=torch.float32)[:, None]
    target_return = ep_return.clone()  # (bs, t + 1)
    A = actor.predict_action.out_features
    states = torch.zeros((0, mean.shape[0]))
    actions = [torch.zeros((1, A))]
    timesteps = torch.zeros((1, 1), dtype=torch.long)
    out = []
    for t, (obs, draw) in enumerate(zip(case["observations"], case["draws"])):
        cur = torch.tensor(obs, dtype=torch.float32)[None]
        states = torch.cat([states, cur], 0)
        s_hist = ((states - mean) / std).reshape(1, -1, mean.shape[0]).repeat_interleave(rows, 0)
        a_hist = torch.cat(actions, 0).reshape(1, -1, A).repeat_interleave(rows, 0)
        ts = timesteps.reshape(1, -1).repeat_interleave(rows, 0)
        rtg = target_return.reshape(bs, -1, 1).repeat_interleave(copies, 0)
        s_hist, a_hist, ts, rtg = s_hist[:, -K:], a_hist[:, -K:], ts[:, -K:], rtg[:, -K:]
        pad = K - s_hist.shape[1]
        mask = torch.cat([torch.zeros(pad), torch.ones(s_hist.shape[1])]).reshape(1, -1).repeat_interleave(rows, 0)
        zpad = lambda x: torch.cat([torch.zeros((rows, pad) + x.shape[2:], dtype=x.dtype), x], 1)
        s_hist, a_hist, ts, rtg = zpad(s_hist), zpad(a_hist), zpad(ts), zpad(rtg)
        noise = torch.tensor(draw["noise"], dtype=torch.float32)
        assert noise.shape[0] == rows - bs if copies > 1 else noise.shape[0] == 0
        if copies > 1:
            rtg[bs:, -1, 0] = rtg[bs:, -1, 0] + noise * case["rtg_noise"]
        with torch.no_grad():
            pred = actor(s_hist, a_hist, rtg, ts, mask)[:, -1]
            sa = torch.cat([s_hist[:, -1], pred], -1)
            q = torch.min(critic_t.q1(sa), critic_t.q2(sa))[:, 0]
        if case["selection"] == "softmax":
            cdf = torch.cumsum(F.softmax(q.double(), dim=-1), 0)
            chosen = int(torch.searchsorted(cdf, torch.tensor([draw["u"]], dtype=torch.float64), right=True)[0].clamp(max=rows - 1))
        else:
            chosen = int(torch.argmax(q))
        action = pred[chosen]
        actions.insert(-1, action.reshape(1, A))
        out.append(dict(candidate_rtgs=rtg[:, -1, 0].tolist(), targets=target_return[:, -1].tolist(),
                        scores=q.tolist(), chosen=chosen, action=action.tolist()))
        target_return = torch.cat([target_return, target_return[:, -1:] - ep_return / dec], 1)
        timesteps = torch.cat([timesteps, torch.ones((1, 1), dtype=torch.long) * (t + 1)], 1)
    return out


def bench(args):
    """Times the authors' full training step (dropout on, EMA actor in train mode) on a random
    batch; prints {"median_s", "steps", "peak_rss_mb", "threads"} as JSON."""
    import resource
    import time

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    O, A, MAXT = 17, 6, 1000
    D, L, H, K, B = args.embed, args.layers, args.heads, args.k, args.batch
    actor = DecisionTransformer(O, A, D, L, H, 4 * D, MAXT, p=0.1)
    ema = DecisionTransformer(O, A, D, L, H, 4 * D, MAXT, p=0.1)
    ema.load_state_dict(actor.state_dict())
    critic, critic_t = Critic(O + A, D, 3), Critic(O + A, D, 3)
    critic_t.load_state_dict(critic.state_dict())
    for m in [ema, critic_t]:
        for p in m.parameters():
            p.requires_grad_(False)
    a_opt = torch.optim.Adam(actor.parameters(), lr=3e-4, weight_decay=1e-4)
    c_opt = torch.optim.Adam(critic.parameters(), lr=3e-4)
    g = torch.Generator().manual_seed(0)
    x = dict(
        s=torch.randn(B, K, O, generator=g), a=torch.rand(B, K, A, generator=g) * 2 - 1, r=torch.randn(B, K, generator=g),
        d=torch.zeros(B, K), rtg=torch.randn(B, K + 1, 1, generator=g), t=torch.randint(0, MAXT, (B, K), generator=g),
        mask=torch.ones(B, K),
    )
    times = []
    for i in range(args.steps + 1):
        t0 = time.perf_counter()
        one_step(actor, ema, critic, critic_t, a_opt, c_opt, x, 2000 + i, 50000, 0.99, 3.0, 9.0, 0.005, 0.995)
        times.append(time.perf_counter() - t0)
    times = sorted(times[1:])
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # Inference as the authors' code does it (dtr-spec section 11): every candidate row (5 targets,
    # times 10 noisy copies under softmax) through the whole context, then min(Q1', Q2').
    actor.eval()
    inference = {}
    for name, rows in [("softmax", 50), ("argmax", 5)]:
        s, a = torch.randn(rows, K, O, generator=g), torch.rand(rows, K, A, generator=g) * 2 - 1
        rtg, t = torch.randn(rows, K, 1, generator=g), torch.randint(0, MAXT, (rows, K), generator=g)
        mask = torch.ones(rows, K)
        per = []
        for i in range(args.actions + 1):
            t0 = time.perf_counter()
            with torch.no_grad():
                pred = actor(s, a, rtg, t, mask)[:, K - 1]
                sa = torch.cat([s[:, K - 1], pred], -1)
                q = torch.min(critic_t.q1(sa), critic_t.q2(sa))[:, 0]
                int(torch.argmax(q))
            per.append(time.perf_counter() - t0)
        per = sorted(per[1:])
        inference[name] = dict(seconds_per_action=per[len(per) // 2], candidates=rows)
    print(json.dumps(dict(median_s=times[len(times) // 2], steps=args.steps, peak_rss_mb=rss, threads=args.threads, torch=torch.__version__, inference=inference)))


def one_step(actor, ema, critic, critic_t, a_opt, c_opt, x, step, max_steps, gamma, eta_max, grad_norm, tau, ema_decay):
    """The authors' train_step (dtr-spec §10), for timing."""
    T = x["s"].shape[1]
    sa = torch.cat([x["s"], x["a"]], -1)
    q1, q2 = critic.q1(sa)[..., 0], critic.q2(sa)[..., 0]
    with torch.no_grad():
        a_boot = ema(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"])[:, T - 1]
        s_last = x["s"][:, T - 1]
        sl = torch.cat([s_last, a_boot], -1)
        qn = torch.min(critic_t.q1(sl), critic_t.q2(sl))[:, 0]
        nd = 1 - x["d"][:, T - 1]
        r = x["r"].clone()
        r[:, T - 1] = 0
        disc = gamma ** torch.arange(T, dtype=torch.float32)
        # y_i = sum_{j=i}^{T-2} g^{j-i} r_j + nd g^{T-1-i} Q'
        y = torch.stack([(r[:, i:] * disc[: T - i]).sum(1) + nd * gamma ** (T - 1 - i) * qn for i in range(T)], 1)
    cm = x["mask"][:, : T - 1] > 0
    critic_loss = F.mse_loss(q1[:, : T - 1][cm], y[:, : T - 1][cm]) + F.mse_loss(q2[:, : T - 1][cm], y[:, : T - 1][cm])
    c_opt.zero_grad()
    critic_loss.backward()
    torch.nn.utils.clip_grad_norm_(critic.parameters(), grad_norm)
    c_opt.step()
    pred = actor(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"])
    m = x["mask"] > 0
    bc = F.mse_loss(pred[m], x["a"][m])
    sp = torch.cat([x["s"], pred], -1)
    q1p, q2p = critic.q1(sp)[..., 0][m], critic.q2(sp)[..., 0][m]
    q_loss = -q1p.mean() / q2p.abs().mean().detach()
    loss = bc + eta_max * step / max_steps * q_loss
    a_opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(actor.parameters(), grad_norm)
    a_opt.step()
    with torch.no_grad():
        if step % 5 == 0:
            for pe, pa in zip(ema.parameters(), actor.parameters()):
                pe.mul_(ema_decay).add_(pa, alpha=1 - ema_decay)
        for pt, pc in zip(critic_t.parameters(), critic.parameters()):
            pt.mul_(1 - tau).add_(pc, alpha=tau)
    return loss.item()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--parity", help="the folder of preflab's parity inputs; expected values are written there")
    ap.add_argument("--bench", action="store_true", help="time the training step instead of writing fixtures")
    ap.add_argument("--embed", type=int, default=256)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--actions", type=int, default=50, help="timed inference actions (--bench)")
    args = ap.parse_args()
    if args.bench:
        return bench(args)
    if not args.parity:
        ap.error("--parity DIR or --bench")
    torch.set_num_threads(1)
    parity(args.parity)


if __name__ == "__main__":
    main()

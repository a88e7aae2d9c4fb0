#!/usr/bin/env python3
"""A PyTorch port of the authors' DTR training step, written from
shared/reference/dtr-spec.md (sections 8-10), to produce parity fixtures for preflab.

It builds the authors' networks (Decision Transformer on kzl's GPT-2 with Conv1D layers,
twin Mish critics), runs two training steps (critic update, actor update, EMA and Polyak
targets, cosine LR, Adam with coupled L2, clip_grad_norm_) on two fixed batches, and writes:

  config.json      the preflab DtrConfig fields used, and the start step
  batches.json     the two batches (preflab's Batch layout)
  weights/*.safetensors   initial actor, actor_target, critic, critic_target (preflab names,
                   Linear weights [in, out])
  expected.json    per step: n-step targets y, critic/bc/q/actor losses, eta, lr
  expected/*.safetensors  step 1 gradients (before clipping), weights after steps 1 and 2

Dropout is 0 here: PyTorch's and preflab's masks come from different generators. The random
choice of Q head (u > 0.5 in the code) is taken from preflab's documented hash
`q_head_first(seed, step)` so that both sides make the same draw.

Usage: python scripts/dtr_torch.py --out tests/fixtures/dtr_parity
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

    def forward(self, x, attention_mask):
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
        w = self.attn_drop(F.softmax(w, dim=-1))
        a = (w @ v).permute(0, 2, 1, 3).reshape(b, l, d)
        x = x + self.resid_drop(self.attn_proj(a))
        x = x + self.mlp_drop(self.mlp_proj(F.relu(self.c_fc(self.ln_2(x)))))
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

    def forward(self, states, actions, rtg, timesteps, mask):
        b, k, _ = states.shape
        t = self.embed_timestep(timesteps)
        s = self.embed_state(states) + t
        a = self.embed_action(actions) + t
        r = self.embed_return(rtg) + t
        x = torch.stack((r, s, a), dim=1).permute(0, 2, 1, 3).reshape(b, 3 * k, self.d)
        x = self.embd_drop(self.embed_ln(x))
        m = torch.stack((mask, mask, mask), dim=1).permute(0, 2, 1).reshape(b, 3 * k)
        attention_mask = (1.0 - m[:, None, None, :]) * -10000.0
        for blk in self.blocks:
            x = blk(x, attention_mask)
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


def make_batch(rng, b, k, obs, act, max_t, pad_rows, terminal_rows):
    mask = np.ones((b, k), np.float32)
    for bi, pad in pad_rows.items():
        mask[bi, :pad] = 0
    states = rng.normal(size=(b, k, obs)).astype(np.float32)
    actions = np.clip(rng.normal(size=(b, k, act)) * 0.5, -0.999, 0.999).astype(np.float32)
    rewards = rng.normal(size=(b, k)).astype(np.float32)
    dones = np.zeros((b, k), np.float32)
    rtg = (rng.normal(size=(b, k + 1)) + 2.0).astype(np.float32)
    timesteps = np.zeros((b, k), np.int64)
    for bi in range(b):
        start = int(rng.integers(0, max_t - k))
        timesteps[bi] = np.arange(start, start + k)
    for bi in terminal_rows:
        dones[bi, k - 1] = 1
    # Padding as preflab/the authors write it.
    actions[mask == 0] = 0
    rewards[mask == 0] = 0
    dones[mask == 0] = 1
    timesteps[mask == 0] = 0
    for bi, pad in pad_rows.items():
        rtg[bi, :pad] = 0
    return dict(
        batch=b, k=k, obs_dim=obs, act_dim=act,
        states=states.reshape(-1).tolist(), actions=actions.reshape(-1).tolist(),
        rewards=rewards.reshape(-1).tolist(), dones=dones.reshape(-1).tolist(),
        returns_to_go=rtg.reshape(-1).tolist(), timesteps=timesteps.reshape(-1).tolist(),
        mask=mask.reshape(-1).tolist(),
    )


def to_t(batch):
    b, k, o, a = batch["batch"], batch["k"], batch["obs_dim"], batch["act_dim"]
    f = lambda key, shape: torch.tensor(np.array(batch[key], np.float32).reshape(shape))
    return dict(
        s=f("states", (b, k, o)), a=f("actions", (b, k, a)), r=f("rewards", (b, k)),
        d=f("dones", (b, k)), rtg=f("returns_to_go", (b, k + 1, 1)),
        t=torch.tensor(np.array(batch["timesteps"], np.int64).reshape(b, k)), mask=f("mask", (b, k)),
    )


class Adam:
    """torch.optim.Adam, kept explicit so the fixture states exactly what runs."""

    def __init__(self, params, weight_decay):
        self.opt = torch.optim.Adam(params, lr=1.0, weight_decay=weight_decay)

    def step(self, lr):
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.opt.step()


def cosine(base, lr_min, step, steps, stages):
    per = max(steps // stages, 1)
    k = step // per
    return lr_min + (base - lr_min) * (1 + math.cos(math.pi * k / stages)) / 2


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
    print(json.dumps(dict(median_s=times[len(times) // 2], steps=args.steps, peak_rss_mb=rss, threads=args.threads, torch=torch.__version__)))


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
    ap.add_argument("--out")
    ap.add_argument("--bench", action="store_true", help="time the training step instead of writing fixtures")
    ap.add_argument("--embed", type=int, default=256)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--k", type=int, default=20)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.bench:
        return bench(args)
    if not args.out:
        ap.error("--out is required to write fixtures")
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    O, A, D, LAYERS, HEADS, INNER, MAXT, K, B = 3, 2, 32, 2, 2, 64, 50, 5, 4
    cfg = dict(
        critic=True, context_len=K, embed_dim=D, n_layer=LAYERS, n_head=HEADS, n_inner=INNER,
        max_ep_len=MAXT, dropout=0.0, critic_hidden=16, critic_depth=3, critic_activation="mish",
        batch_size=B, steps=2000, lr=3e-4, critic_lr=3e-4, weight_decay=1e-4, critic_weight_decay=0.0,
        grad_norm=1.0, lr_decay=True, lr_stages=50, lr_min=0.0, discount=0.99, tau=0.005, eta_max=3.0,
        eta2=1.0, eta_schedule="linear", q_normalization="other-head-at-policy", actor_target="ema",
        ema_decay=0.995, ema_every=5, ema_start=1000, ema_dropout=True, drop_last_reward_on_terminal=True,
        seed=7,
    )
    start_step = 1500
    actor = DecisionTransformer(O, A, D, LAYERS, HEADS, INNER, MAXT)
    ema = DecisionTransformer(O, A, D, LAYERS, HEADS, INNER, MAXT)
    critic = Critic(O + A, 16, 3)
    critic_t = Critic(O + A, 16, 3)
    for m in [ema, critic_t]:
        for p in m.parameters():
            p.requires_grad_(False)
    # Distinct targets (a real run's differ from the online nets by then).
    os.makedirs(os.path.join(args.out, "weights"), exist_ok=True)
    os.makedirs(os.path.join(args.out, "expected"), exist_ok=True)
    save_file(values(dt_names(actor)), os.path.join(args.out, "weights/actor.safetensors"))
    save_file(values(dt_names(ema)), os.path.join(args.out, "weights/actor_target.safetensors"))
    save_file(values(critic_names(critic)), os.path.join(args.out, "weights/critic.safetensors"))
    save_file(values(critic_names(critic_t)), os.path.join(args.out, "weights/critic_target.safetensors"))

    batches = [
        make_batch(rng, B, K, O, A, MAXT, {1: 2}, [2]),
        make_batch(rng, B, K, O, A, MAXT, {3: 4}, [0]),
    ]
    a_opt = Adam(actor.parameters(), cfg["weight_decay"])
    c_opt = Adam(critic.parameters(), 0.0)
    gamma, T = cfg["discount"], K
    expected = []
    for n, batch in enumerate(batches):
        step = start_step + n
        x = to_t(batch)
        lr = cosine(3e-4, 0.0, step, cfg["steps"], cfg["lr_stages"])
        # 10.1 critic.
        sa = torch.cat([x["s"], x["a"]], -1)
        q1, q2 = critic.q1(sa)[..., 0], critic.q2(sa)[..., 0]
        with torch.no_grad():
            a_boot = ema(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"])[:, T - 1]
            s_last = x["s"][:, T - 1]
            qn = torch.min(critic_t.q1(torch.cat([s_last, a_boot], -1)), critic_t.q2(torch.cat([s_last, a_boot], -1)))[:, 0]
            nd = 1 - x["d"][:, T - 1]
            r = x["r"].clone()
            r[:, T - 1] = 0
            y = torch.zeros(B, T)
            for i in range(T):
                acc = torch.zeros(B)
                for j in range(i, T - 1):
                    acc = acc + gamma ** (j - i) * r[:, j]
                y[:, i] = acc + nd * gamma ** (T - 1 - i) * qn
        cm = x["mask"][:, : T - 1] > 0
        critic_loss = F.mse_loss(q1[:, : T - 1][cm], y[:, : T - 1][cm]) + F.mse_loss(q2[:, : T - 1][cm], y[:, : T - 1][cm])
        c_opt.opt.zero_grad()
        critic_loss.backward()
        critic_grads = layout_grads(critic, critic_names)
        torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg["grad_norm"])
        c_opt.step(lr)
        # 10.2 actor.
        pred = actor(x["s"], x["a"], x["rtg"][:, :T], x["t"], x["mask"])
        m = x["mask"] > 0
        bc = F.mse_loss(pred[m], x["a"][m])
        sp = torch.cat([x["s"], pred], -1)
        q1p, q2p = critic.q1(sp)[..., 0][m], critic.q2(sp)[..., 0][m]
        if q_head_first(cfg["seed"], step):
            q_loss = -q1p.mean() / q2p.abs().mean().detach()
        else:
            q_loss = -q2p.mean() / q1p.abs().mean().detach()
        eta = cfg["eta_max"] * step / cfg["steps"]
        actor_loss = cfg["eta2"] * bc + eta * q_loss
        a_opt.opt.zero_grad()
        critic.zero_grad()
        actor_loss.backward()
        actor_grads = layout_grads(actor, dt_names)
        torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg["grad_norm"])
        a_opt.step(lr)
        # 10.3 targets.
        with torch.no_grad():
            if step > cfg["ema_start"] and step % cfg["ema_every"] == 0:
                for pe, pa in zip(ema.parameters(), actor.parameters()):
                    pe.mul_(cfg["ema_decay"]).add_(pa, alpha=1 - cfg["ema_decay"])
            for pt, pc in zip(critic_t.parameters(), critic.parameters()):
                pt.mul_(1 - cfg["tau"]).add_(pc, alpha=cfg["tau"])
        expected.append(dict(
            step=step, lr=lr, eta=eta, head_first=bool(q_head_first(cfg["seed"], step)),
            y=y.reshape(-1).tolist(), critic=critic_loss.item(), bc=bc.item(), q=q_loss.item(), actor=actor_loss.item(),
        ))
        tag = f"step{n + 1}"
        if n == 0:
            save_file(actor_grads, os.path.join(args.out, "expected/actor_grads.safetensors"))
            save_file(critic_grads, os.path.join(args.out, "expected/critic_grads.safetensors"))
        save_file(values(dt_names(actor)), os.path.join(args.out, f"expected/actor_{tag}.safetensors"))
        save_file(values(dt_names(ema)), os.path.join(args.out, f"expected/actor_target_{tag}.safetensors"))
        save_file(values(critic_names(critic)), os.path.join(args.out, f"expected/critic_{tag}.safetensors"))
        save_file(values(critic_names(critic_t)), os.path.join(args.out, f"expected/critic_target_{tag}.safetensors"))
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(dict(config=cfg, start_step=start_step, torch=torch.__version__), f, indent=1)
    with open(os.path.join(args.out, "batches.json"), "w") as f:
        json.dump(batches, f)
    with open(os.path.join(args.out, "expected.json"), "w") as f:
        json.dump(expected, f, indent=1)


if __name__ == "__main__":
    main()

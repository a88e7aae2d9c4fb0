#!/usr/bin/env python3
"""The DTR authors' reward ensemble in PyTorch, timed as `preflab bench reward` times preflab's.

Same model (members x [Linear(I,256), LeakyReLU, Linear(256,256), LeakyReLU, Linear(256,256),
LeakyReLU, Linear(256,1), tanh]), same loss (soft-label cross-entropy on summed segment
rewards), same schedule (one Adam over all members, lr 3e-4; each member its own permutation;
batch 64), on random data of the same shape. CPU, --threads threads. Prints one JSON object.

Needs torch, which is not in scripts/requirements.txt (its PyPI wheel brings ~5 GB of CUDA
libraries): install it into a virtual environment outside the repo and pass its python to
`preflab bench reward --torch-python`.
"""
import argparse
import json
import time

import numpy as np
import torch
import torch.nn as nn


def member(inp, hidden=256, depth=3):
    layers, d = [], inp
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.LeakyReLU()]
        d = hidden
    layers += [nn.Linear(d, 1), nn.Tanh()]
    return nn.Sequential(*layers)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--obs-dim", type=int, default=11)
    p.add_argument("--act-dim", type=int, default=3)
    p.add_argument("--pairs", type=int, default=2000)
    p.add_argument("--len", type=int, default=200)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--members", type=int, default=3)
    p.add_argument("--rows", type=int, default=1_000_000)
    p.add_argument("--relabel-batch", type=int, default=8192)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    inp = a.obs_dim + a.act_dim
    n_rows = max(a.rows, a.pairs * a.len)
    data = torch.from_numpy(rng.standard_normal((n_rows, inp)).astype(np.float32))
    starts = rng.integers(0, n_rows - a.len, size=(a.pairs, 2))
    labels = rng.choice([0.0, 0.5, 1.0], size=a.pairs).astype(np.float32)
    nets = [member(inp) for _ in range(a.members)]
    opt = torch.optim.Adam([q for n in nets for q in n.parameters()], lr=3e-4)
    offs = np.arange(a.len)

    def epoch():
        perms = [rng.permutation(a.pairs) for _ in nets]
        for i in range((a.pairs + a.batch - 1) // a.batch):
            opt.zero_grad()
            total = 0.0
            for m, net in enumerate(nets):
                idx = perms[m][i * a.batch:(i + 1) * a.batch]
                rows = (starts[idx][:, :, None] + offs).reshape(-1)  # [B, 2, L] rows
                x = data[torch.from_numpy(rows)]
                r = net(x).view(len(idx), 2, a.len).sum(-1)  # [B, 2]
                y = torch.from_numpy(labels[idx])
                target = torch.stack([1 - y, y], 1)
                total = total + -(target * torch.log_softmax(r, 1)).sum(1).mean()
            total.backward()
            opt.step()

    epoch()  # warm-up
    t0 = time.perf_counter()
    epoch()
    epoch_s = time.perf_counter() - t0

    with torch.no_grad():
        t0 = time.perf_counter()
        for s in range(0, a.rows, a.relabel_batch):
            x = data[s:s + a.relabel_batch]
            for net in nets:
                net(x)
        relabel_s = time.perf_counter() - t0
    print(json.dumps({"torch": torch.__version__, "threads": a.threads, "epoch_s": epoch_s,
                      "relabel_s": relabel_s, "pairs": a.pairs, "len": a.len, "rows": a.rows}))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""The DTR authors' released code (TU2021/DTR) as a peer of preflab: a benchmark script, not a test.

Both sides get the same inputs and are scored by the same evaluator, on preflab's environment:

1. Inputs, made once by preflab: `dataset generate` (a built-in dataset, D4RL HDF5 layout),
   `labels teach` (oracle teacher), `labels export --format uni-rlhf` (the pickle triple the
   authors' reward learning reads), and for preflab's side `reward train` (all labels:
   `validation_fraction=0`, as the authors have no split) and `relabel --norm ensemble`.
2. The authors' side runs their code from the checkout given by --authors (never copied into
   this repo), each stage in a child Python with stub modules in `sys.modules` for what they
   import but do not need here (`gym`, `d4rl`, `mujoco_py`, `torchvision`, `pandas`);
   `d4rl.qlearning_dataset` is D4RL's function on the preflab HDF5 file, actions mapped to
   the unit box as preflab's ActionScale does (their tanh head and ±0.999 clip assume [-1, 1]):
   - reward learning: `reward_learning/rlhf/train_reward_model.py::train`, configured by their
     `cfgs/default.yaml` and `parse_cfg` with the README's values (3 members, 50 epochs, seed
     999) on the exported labels. Their `RewardModel` hard-codes `device="cuda:0"`; a subclass
     passing `device="cpu"` replaces it in their modules, nothing else is changed;
   - relabel: `save_traj_dataset.py::train` (each member's reward on every q-learning row);
   - `D4RL/create_dataset_pref.py` (ensemble normalization, 1000-row paths), run as written
     with its constants `names` and `DATASET_DIR` replaced in its syntax tree;
   - policy: their `DecisionTransformer` and `Critic` (`decision_transformer/models/ql_DT.py`)
     trained by their `Trainer` (`decision_transformer/training/ql_trainer.py`) with the
     README's flags (`--k_rewards --use_discount --lr_decay --norm_r`, grad_norm 9, EMA 0.995
     every 5 steps after step 1000, tau 0.005, RTG scale 10, max_ep_len 1000), driven by a
     re-implementation of `experiment.py::experiment` from the trajectory pickle on (its
     `get_batch` line by line): their driver builds a MuJoCo env, raises NotImplementedError
     for other tasks and reads a hard-coded path. `eval_fns` (which their Trainer always calls)
     returns nothing; the policy is evaluated afterwards by preflab, like preflab's own.
   Their reward learning runs as released (it needs no simulator). `--reward-source preflab`
   trains their DT on preflab's ensemble members instead (normalized by their
   create_dataset_pref.py), to isolate policy learning from reward learning; the output says
   which path ran.
3. Adapter: the trained actor and target critic are copied into the port of
   `scripts/dtr_torch.py` and written under preflab's names and layouts by its `dt_names` /
   `critic_names`, as a preflab policy bundle with the authors' inference settings (their state
   mean/std and max path return, RTG scale 10, targets c * R_max for c in {0.5, 0.75, 1, 1.5, 2},
   50 candidates with RTG noise 0.1 sampled from softmax(Q), decrement R0/1000). Checks, each
   to --adapter-tol (default 1e-5), or the script stops: (a) the port's forward vs theirs on a
   fixed random batch; (b) the bundle file run by NumPy (`scripts/bundle_forward.py`) vs theirs;
   (c) preflab itself: an argmax copy of the bundle is evaluated by `preflab eval --mcap` for
   one episode, replayed through their own `evaluate_episode_rtg` and `get_action` (noise off,
   the softmax draw replaced by argmax, preflab's action fed back each step): preflab's action
   must equal one of their candidates, and that candidate their pick or one whose Q is within
   1e-5 (relative) of the best.
4. preflab's side: `preflab train --algo dtr` on preflab's relabeled data, same network, batch,
   context, steps and seed, `--preset d4rl-paper` (the authors' schedules and 1000-row chunks),
   `rtg_rule=multiple` (their c * R_max) and `lr_stages` = their iterations; `preflab eval`.
5. Output: per side the normalized score (mean ± std over episodes, and over seeds with
   --seeds > 1), seconds per training step, training and side total seconds; whether the
   difference exceeds twice its standard error; diagnostics for finding out why (reward
   correlations, max path return, final losses). --json prints one object instead. Times are
   a measurement only on an otherwise idle machine: the share of the CPUs busy just before each
   timed training is recorded, and a warning printed above 20%.

Every step is skipped when its output exists, so a rerun resumes (a folder made with other
settings is refused). Needs torch, transformers (4.46.3 works; later releases dropped modules
their GPT-2 file imports), h5py, safetensors, omegaconf, termcolor, tqdm and mcap, in a virtual
environment outside the repo (a missing one is named with its pip line).

    mkdir -p /tmp/dtr-authors   # DTR_CLONE: a clone of TU2021/DTR (here /work/.mirror/TU2021+DTR/repo)
    git -C DTR_CLONE archive HEAD | tar -x -C /tmp/dtr-authors
    python scripts/authors_peer.py --authors /tmp/dtr-authors --dataset maze-medium-stitch \
        --steps 10000 --seeds 3 --episodes 10 --out peer-maze

A smoke test of the whole chain in about a minute on an idle machine (not a measurement):

    python scripts/authors_peer.py --authors /tmp/dtr-authors --dataset maze-medium-stitch \
        --dataset-steps 5000 --queries 100 --len 25 --steps 50 --embed 32 --layers 1 --heads 2 \
        --batch 16 --episodes 2 --out /tmp/peer-smoke
"""

import argparse
import ast
import contextlib
import fcntl
import hashlib
import importlib.machinery
import json
import math
import os
import pickle
import random
import shutil
import subprocess
import sys
import time
import types
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

# The built-in datasets of `preflab bench paper` (src/cli/bench/paper/tasks.rs: BUILTIN).
DATASETS = {
    "maze-medium-replay": ("point-maze-medium-dense", "medium-replay", 100_000),
    "maze-large-replay": ("point-maze-large-dense", "medium-replay", 100_000),
    "maze-medium-expert": ("point-maze-medium-dense", "medium-expert", 100_000),
    "pendulum-replay": ("pendulum", "medium-replay", 50_000),
    "mountain-car-replay": ("mountain-car", "medium-replay", 50_000),
    "maze-medium-stitch": ("point-maze-medium-dense", "waypoints", 100_000),
}

# The authors' fixed settings (README command line, experiment.py, ql_trainer.py; dtr-spec §13).
AUTHORS = dict(
    scale=10.0, max_ep_len=1000, dropout=0.1, lr=3e-4, lr_min=0.0, weight_decay=1e-4, grad_norm=9.0,
    discount=0.99, tau=0.005, eta2=1.0, lambda_=1.0, multipliers=[0.5, 0.75, 1.0, 1.5, 2.0],
    copies=10, rtg_noise=0.1, reward_epochs=50, reward_seed=999, ensemble=3,
)

NEEDS = [
    ("numpy", "numpy"), ("h5py", "h5py"), ("torch", "torch"), ("safetensors", "safetensors"),
    ("transformers", "transformers==4.46.3"), ("omegaconf", "omegaconf"), ("termcolor", "termcolor"),
    ("tqdm", "tqdm"), ("mcap", "mcap"),
]


def check_packages():
    missing = []
    for mod, pip in NEEDS:
        try:
            __import__(mod)
        except ImportError:
            missing.append(pip)
    if missing:
        sys.exit(
            "authors_peer.py: missing Python packages: " + ", ".join(missing) + "\n"
            "Install them into a virtual environment outside the repo, e.g.\n"
            f"  {sys.executable} -m pip install " + " ".join(missing)
        )
    import transformers

    try:
        from transformers.modeling_utils import SequenceSummary  # noqa: F401
        from transformers.utils import model_parallel_utils  # noqa: F401
    except ImportError as e:
        sys.exit(
            f"authors_peer.py: transformers {transformers.__version__} lacks what the authors' "
            f"decision_transformer/models/trajectory_gpt2.py imports ({e}); 4.46.3 has it:\n"
            f"  {sys.executable} -m pip install transformers==4.46.3"
        )


def say(msg):
    print(msg, file=sys.stderr, flush=True)


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_json(path):
    with open(path) as f:
        return json.load(f)


def read_optional(path):
    return read_json(path) if os.path.exists(path) else {}


def write_json(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# preflab


class Preflab:
    def __init__(self, binary, threads):
        self.binary = binary
        self.env = dict(os.environ, RAYON_NUM_THREADS=str(threads))

    def __call__(self, *args, log=None):
        cmd = [self.binary, *map(str, args)]
        out = subprocess.run(cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if log:
            with open(log, "a") as f:
                f.write("$ " + " ".join(cmd) + "\n" + out.stderr + "\n")
        if out.returncode != 0:
            sys.exit(f"authors_peer.py: `{' '.join(cmd)}` failed:\n{out.stderr.strip()[-4000:]}")
        return out.stdout

    def json(self, *args, log=None):
        text = self(*args, "--json", log=log)
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            sys.exit(f"authors_peer.py: preflab {args[0]} printed no JSON:\n{text[-2000:]}")


def env_spec(pf, env):
    for line in pf("env", "list", "--json").splitlines():
        spec = json.loads(line)
        if spec.get("name") == env:
            return spec
    sys.exit(f"authors_peer.py: preflab has no environment {env!r} (see `preflab env list`)")


def action_bounds(spec):
    """(low, high) of the action box, from `preflab env list --json`."""
    space = spec["action_space"]
    box = space.get("Box", space) if isinstance(space, dict) else space
    return [float(x) for x in box["low"]], [float(x) for x in box["high"]]


def busy_share(seconds=0.5):
    """Share of the CPUs busy over `seconds` (from /proc/stat; None elsewhere): taken just
    before a timed training, while this script itself sleeps."""
    def sample():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]

    try:
        t0, i0 = sample()
        time.sleep(seconds)
        t1, i1 = sample()
    except OSError:
        return None
    return 1 - (i1 - i0) / max(t1 - t0, 1)


def prepare(a, pf, d, times):
    """The shared inputs: dataset, labels, their Uni-RLHF export, preflab's reward and relabel."""
    os.makedirs(d, exist_ok=True)
    log = os.path.join(d, "preflab.log")
    p = lambda f: os.path.join(d, f)
    if not os.path.exists(p("dataset.hdf5")):
        pf("dataset", "generate", "--env", a.env, "--policy", a.policy, "--steps", a.dataset_steps,
           "--seed", a.data_seed, "--out", p("dataset.hdf5.partial"), log=log)
        os.replace(p("dataset.hdf5.partial"), p("dataset.hdf5"))
    if not os.path.exists(p("labels.jsonl")):
        pf("labels", "teach", "--dataset", p("dataset.hdf5"), "--teacher", "oracle", "--queries", a.queries,
           "--len", a.len, "--seed", a.data_seed, "--out", p("labels.jsonl.partial"), log=log)
        os.replace(p("labels.jsonl.partial"), p("labels.jsonl"))
    labels_dir = p(f"uni-rlhf/{a.env}_human_labels")
    if not os.path.isdir(labels_dir):
        tmp = labels_dir + ".partial"
        shutil.rmtree(tmp, ignore_errors=True)
        pf.json("labels", "export", "--format", "uni-rlhf", "--labels", p("labels.jsonl"), "--dataset",
                p("dataset.hdf5"), "--out", tmp, "--domain", "preflab", "--env", a.env, log=log)
        os.replace(tmp, labels_dir)
    if not os.path.exists(p("reward/config.json")):
        # All labels, no held-out share: the authors' reward learning has no split.
        shutil.rmtree(p("reward"), ignore_errors=True)
        t0 = time.perf_counter()
        pf("reward", "train", "--dataset", p("dataset.hdf5"), "--labels", p("labels.jsonl"), "--out", p("reward"),
           "--set", f"max_epochs={AUTHORS['reward_epochs']}", "--set", "validation_fraction=0", log=log)
        times["preflab reward train"] = time.perf_counter() - t0
    if not os.path.exists(p("relabeled.hdf5")):
        t0 = time.perf_counter()
        pf("relabel", "--dataset", p("dataset.hdf5"), "--reward", p("reward"), "--norm", "ensemble",
           "--out", p("relabeled.hdf5.partial"), log=log)
        os.replace(p("relabeled.hdf5.partial"), p("relabeled.hdf5"))
        times["preflab relabel"] = time.perf_counter() - t0
    names = sorted(os.listdir(labels_dir))
    label_file = next(n for n in names if n.startswith("human_label_"))
    num = int(label_file.split("_num_")[1].split("_")[0])
    return labels_dir, label_file, num


# ---------------------------------------------------------------------------------------------
# The authors' side: stub modules and the D4RL view of a preflab file


def qlearning_rows(h5):
    """Raw rows of D4RL's `qlearning_dataset`: i < N-1 whose timeout flag is off (dtr-spec §1)."""
    import numpy as np

    n = h5["rewards"].shape[0]
    if "timeouts" not in h5:
        sys.exit("authors_peer.py: the dataset has no `timeouts`: D4RL's q-learning view needs them")
    timeouts = np.asarray(h5["timeouts"][:]).astype(bool).reshape(-1)
    return np.flatnonzero(~timeouts[: n - 1])


def to_unit(x, low, high):
    """The env's action box to the policy's (-1, 1), as preflab's ActionScale (identity on
    [-1, 1] boxes): the authors' tanh head cannot reach a wider box."""
    import numpy as np

    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    if np.all(low == -1) and np.all(high == 1):
        return x.astype(np.float32)
    return (2 * (x - low) / (high - low) - 1).astype(np.float32)


def install_stubs(dataset_path, low, high):
    """Puts stub modules into sys.modules for what the authors import but do not use here.
    `d4rl.qlearning_dataset` reads `dataset_path` (D4RL's function, actions mapped to the
    unit box)."""
    import numpy as np

    def stub(name, **attrs):
        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, None)
        m.__file__ = f"<authors_peer.py stub of {name}>"
        m.__dict__.update(attrs)
        sys.modules[name] = m
        if "." in name:
            parent, child = name.rsplit(".", 1)
            setattr(sys.modules[parent], child, m)
        return m

    import h5py

    with h5py.File(dataset_path, "r") as h5:
        obs_dim, act_dim = h5["observations"].shape[1], h5["actions"].shape[1]

    class Box:
        def __init__(self, shape):
            self.shape = shape

        def __repr__(self):
            return f"Box{self.shape}"

    class Env:
        def __init__(self, name):
            self.name = name
            self.observation_space = Box((obs_dim,))
            self.action_space = Box((act_dim,))
            self.unwrapped = self
            self._max_episode_steps = AUTHORS["max_ep_len"]

        def seed(self, seed=None):
            return [seed]

    def qlearning_dataset(env=None, dataset=None, terminate_on_end=False, **kwargs):
        with h5py.File(dataset_path, "r") as h5:
            rows = qlearning_rows(h5)
            obs = np.asarray(h5["observations"][:], np.float32)
            act = np.asarray(h5["actions"][:], np.float32)
            rew = np.asarray(h5["rewards"][:], np.float32).reshape(-1)
            term = np.asarray(h5["terminals"][:]).astype(bool).reshape(-1)
        return dict(observations=obs[rows], actions=to_unit(act[rows], low, high), next_observations=obs[rows + 1],
                    rewards=rew[rows], terminals=term[rows])

    stub("gym", make=lambda name, **kw: Env(name), Env=Env)
    stub("d4rl", qlearning_dataset=qlearning_dataset)
    stub("d4rl.gym_mujoco")
    stub("mujoco_py")
    stub("torchvision")
    stub("torchvision.models")
    # reward_learning/rlhf/logger.py imports pandas and never uses it.
    if "pandas" not in sys.modules:
        try:
            import pandas  # noqa: F401
        except ImportError:
            stub("pandas")


@contextlib.contextmanager
def cwd(path):
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def cpu_reward_model(module):
    """Their RewardModel with device="cpu" (they hard-code "cuda:0")."""

    class CpuRewardModel(module.RewardModel):
        def __init__(self, *args, **kwargs):
            kwargs["device"] = "cpu"
            super().__init__(*args, **kwargs)

    return CpuRewardModel


def rlhf_cfg(s, extra):
    """Their config: cfgs/default.yaml merged with command-line values by their parse_cfg."""
    from pathlib import Path

    from cfg import parse_cfg

    argv = sys.argv
    sys.argv = ["peer", "domain=preflab", f"env={s['env']}", "modality=state", "structure=mlp", "fake_label=false",
                f"ensemble_size={AUTHORS['ensemble']}", f"n_epochs={AUTHORS['reward_epochs']}",
                f"num_query={s['num_query']}", f"len_query={s['len']}", f"data_dir={s['data_dir']}",
                f"seed={AUTHORS['reward_seed']}", *extra]
    try:
        return parse_cfg(Path(s["authors"]) / "reward_learning" / "rlhf" / "cfgs")
    finally:
        sys.argv = argv


def stage_reward(s):
    """Their reward learning, then their relabel, on the exported labels."""
    import torch

    torch.set_num_threads(s["threads"])
    install_stubs(s["dataset"], s["low"], s["high"])
    sys.path.insert(0, os.path.join(s["authors"], "reward_learning", "rlhf"))
    import reward_model
    import save_traj_dataset
    import train_reward_model

    train_reward_model.RewardModel = cpu_reward_model(reward_model)
    save_traj_dataset.RewardModel = train_reward_model.RewardModel
    os.makedirs(s["work"], exist_ok=True)
    with cwd(s["work"]):
        t0 = time.perf_counter()
        train_reward_model.train(rlhf_cfg(s, ["exp_name=peer"]))
        t1 = time.perf_counter()
        found = [os.path.join(r, f) for r, _, fs in os.walk("reward_model_logs") for f in fs if f == "reward_model.pt"]
        if len(found) != 1:
            sys.exit(f"authors_peer.py: expected one reward_model.pt under {s['work']}, found {found}")
        model = os.path.abspath(found[0])
        cfg = rlhf_cfg(s, ["exp_name=peer-relabel", f"reward_model_path={model}", f"pkl_path={s['pkl'][:-4]}"])
        save_traj_dataset.train(cfg)
        t2 = time.perf_counter()
    write_json(s["done"], dict(reward_model=model, train_seconds=t1 - t0, relabel_seconds=t2 - t1))


def stage_members_from_preflab(s):
    """--reward-source preflab: the dict their relabel writes, with preflab's ensemble members."""
    import h5py
    import numpy as np

    with h5py.File(s["relabeled"], "r") as h5:
        rows = qlearning_rows(h5)
        members = np.asarray(h5["infos/reward_members"][:], np.float64)
        obs = np.asarray(h5["observations"][:], np.float32)
        act = np.asarray(h5["actions"][:], np.float32)
        term = np.asarray(h5["terminals"][:]).astype(np.float32).reshape(-1)
    if members.shape[0] != obs.shape[0]:
        members = members.T
    members = members[rows].T  # (members, N), as theirs
    act = np.clip(to_unit(act[rows], s["low"], s["high"]), -0.999, 0.999)
    out = dict(observations=obs[rows], actions=act, next_observations=obs[rows + 1], rewards=members.mean(0),
               dones=term[rows], rewards_ensembles=members)
    with open(s["pkl"], "wb") as f:
        pickle.dump(out, f)
    write_json(s["done"], dict(reward_model="preflab members", train_seconds=0.0, relabel_seconds=0.0))


def stage_trajectories(s):
    """Their D4RL/create_dataset_pref.py as written, for one dataset: the two constants
    `names` and `DATASET_DIR` are replaced in its syntax tree, nothing else."""
    install_stubs(s["dataset"], s["low"], s["high"])
    path = os.path.join(s["authors"], "D4RL", "create_dataset_pref.py")
    with open(path) as f:
        tree = ast.parse(f.read(), path)
    replaced = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
            if name == "names":
                node.value = ast.List(elts=[ast.Constant(s["env"])], ctx=ast.Load())
                replaced.add(name)
            elif name == "DATASET_DIR":
                node.value = ast.Constant(os.path.dirname(s["pkl"]))
                replaced.add(name)
    if replaced != {"names", "DATASET_DIR"}:
        sys.exit(f"authors_peer.py: {path} has changed: could not find {sorted({'names', 'DATASET_DIR'} - replaced)}")
    ast.fix_missing_locations(tree)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        code = compile(tree, path, "exec")
    with cwd(os.path.dirname(s["out"])):
        exec(code, {"__name__": "__main__", "__file__": path})
    made = os.path.join(os.path.dirname(s["out"]), f"{s['env']}.pkl")
    os.replace(made, s["out"])


class QuietLogger:
    """The logger their Trainer.train_iteration writes to; keeps the last values."""

    def __init__(self):
        self.last, self.row = {}, {}

    def record_tabular(self, key, value):
        self.row[key] = float(value)

    def dump_tabular(self, *a, **k):
        self.last.update(self.row)
        self.row = {}

    def log(self, *a, **k):
        pass


def authors_model(s, state_dim, act_dim):
    from decision_transformer.models.ql_DT import Critic, DecisionTransformer

    model = DecisionTransformer(
        state_dim=state_dim, act_dim=act_dim, max_length=s["K"], max_ep_len=AUTHORS["max_ep_len"],
        hidden_size=s["embed"], n_layer=s["layers"], n_head=s["heads"], n_inner=4 * s["embed"],
        activation_function="relu", n_positions=1024, resid_pdrop=AUTHORS["dropout"],
        attn_pdrop=AUTHORS["dropout"], scale=AUTHORS["scale"], sar=False, sa=False, s=False, rtg_no_q=False,
        infer_no_q=False,
    )
    critic = Critic(state_dim, act_dim, hidden_dim=s["embed"])
    return model, critic


def stage_train(s):
    """experiment.py::experiment from the trajectory pickle on, with eval_fns returning {}."""
    import numpy as np
    import torch

    torch.set_num_threads(s["threads"])
    sys.path.insert(0, s["authors"])
    from decision_transformer.training.ql_trainer import Trainer

    device = "cpu"
    seed = s["seed"]
    max_ep_len, scale = AUTHORS["max_ep_len"], AUTHORS["scale"]
    # set_seed(variant['seed'])
    random.seed(seed)
    os.environ["PYTHONHASHSEED"] = str(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)

    with open(s["trajectories"], "rb") as f:
        trajectories = pickle.load(f)
    state_dim = trajectories[0]["observations"].shape[1]
    act_dim = trajectories[0]["actions"].shape[1]

    # --norm_r
    for path in trajectories:
        path["rewards"] = path["rewards_ensembles"]

    states, traj_lens, returns = [], [], []
    for path in trajectories:
        states.append(path["observations"])
        traj_lens.append(len(path["observations"]))
        returns.append(path["rewards"].sum())
    traj_lens, returns = np.array(traj_lens), np.array(returns)
    states = np.concatenate(states, axis=0)
    state_mean, state_std = np.mean(states, axis=0), np.std(states, axis=0) + 1e-6
    num_timesteps = sum(traj_lens)
    max_return = np.max(returns)
    K = s["K"]
    batch_size = s["batch"]
    pct_traj = 1.0
    num_timesteps = max(int(pct_traj * num_timesteps), 1)
    sorted_inds = np.argsort(returns)
    num_trajectories = 1
    timesteps = traj_lens[sorted_inds[-1]]
    ind = len(trajectories) - 2
    while ind >= 0 and timesteps + traj_lens[sorted_inds[ind]] <= num_timesteps:
        timesteps += traj_lens[sorted_inds[ind]]
        num_trajectories += 1
        ind -= 1
    sorted_inds = sorted_inds[-num_trajectories:]
    p_sample = traj_lens[sorted_inds] / sum(traj_lens[sorted_inds])

    def discount_cumsum(x, gamma):
        out = np.zeros_like(x)
        out[-1] = x[-1]
        for t in reversed(range(x.shape[0] - 1)):
            out[t] = x[t] + gamma * out[t + 1]
        return out

    def get_batch(batch_size=256, max_len=K):
        batch_inds = np.random.choice(np.arange(num_trajectories), size=batch_size, replace=True, p=p_sample)
        s_, a, r, d, rtg, ts, mask, target_a = [], [], [], [], [], [], [], []
        for i in range(batch_size):
            traj = trajectories[int(sorted_inds[batch_inds[i]])]
            si = random.randint(0, traj["rewards"].shape[0] - 1)
            s_.append(traj["observations"][si:si + max_len].reshape(1, -1, state_dim))
            a.append(traj["actions"][si:si + max_len].reshape(1, -1, act_dim))
            target_a.append(traj["actions"][si:si + max_len].reshape(1, -1, act_dim))
            if "terminals" in traj:
                d.append(traj["terminals"][si:si + max_len].reshape(1, -1, 1))
            else:
                d.append(traj["dones"][si:si + max_len].reshape(1, -1, 1))
            ts.append(np.arange(si, si + s_[-1].shape[1]).reshape(1, -1))
            ts[-1][ts[-1] >= max_ep_len] = max_ep_len - 1
            traj_rewards = traj["rewards"]  # reward_tune 'no'
            r.append(traj_rewards[si:si + max_len].reshape(1, -1, 1))
            rtg.append(discount_cumsum(traj_rewards[si:], gamma=1.0)[: s_[-1].shape[1] + 1].reshape(1, -1, 1))
            if rtg[-1].shape[1] <= s_[-1].shape[1]:
                rtg[-1] = np.concatenate([rtg[-1], np.zeros((1, 1, 1))], axis=1)
            tlen = s_[-1].shape[1]
            s_[-1] = np.concatenate([np.zeros((1, max_len - tlen, state_dim)), s_[-1]], axis=1)
            s_[-1] = (s_[-1] - state_mean) / state_std
            a[-1] = np.concatenate([np.zeros((1, max_len - tlen, act_dim)), a[-1]], axis=1)
            r[-1] = np.concatenate([np.zeros((1, max_len - tlen, 1)), r[-1]], axis=1)
            target_a[-1] = np.concatenate([np.zeros((1, max_len - tlen, act_dim)), target_a[-1]], axis=1)
            d[-1] = np.concatenate([np.ones((1, max_len - tlen, 1)), d[-1]], axis=1)
            rtg[-1] = np.concatenate([np.zeros((1, max_len - tlen, 1)), rtg[-1]], axis=1) / scale
            ts[-1] = np.concatenate([np.zeros((1, max_len - tlen)), ts[-1]], axis=1)
            mask.append(np.concatenate([np.zeros((1, max_len - tlen)), np.ones((1, tlen))], axis=1))
        f32 = lambda x: torch.from_numpy(np.concatenate(x, axis=0)).to(dtype=torch.float32, device=device)
        s_, a, r, target_a, rtg = f32(s_), f32(a), f32(r), f32(target_a), f32(rtg)
        d = torch.from_numpy(np.concatenate(d, axis=0)).to(dtype=torch.long, device=device)
        ts = torch.from_numpy(np.concatenate(ts, axis=0)).to(dtype=torch.long, device=device)
        mask = torch.from_numpy(np.concatenate(mask, axis=0)).to(device=device)
        return s_, a, r, target_a, d, rtg, ts, mask

    model, critic = authors_model(s, state_dim, act_dim)
    trainer = Trainer(
        model=model, critic=critic, batch_size=batch_size, tau=AUTHORS["tau"], discount=AUTHORS["discount"],
        get_batch=get_batch, loss_fn=lambda s_hat, a_hat, r_hat, s, a, r: torch.mean((a_hat - a) ** 2),
        eval_fns=lambda actor, critic: {}, max_q_backup=False, eta=s["eta"], eta2=AUTHORS["eta2"],
        ema_decay=0.995, step_start_ema=1000, update_ema_every=5, lr=AUTHORS["lr"],
        weight_decay=AUTHORS["weight_decay"], lr_decay=True, lr_maxt=s["iters"], lr_min=AUTHORS["lr_min"],
        grad_norm=AUTHORS["grad_norm"], scale=scale, k_rewards=True, use_discount=True,
    )
    logger = QuietLogger()
    per_iter = s["steps"] // s["iters"]
    t0 = time.perf_counter()
    for it in range(s["iters"]):
        trainer.train_iteration(num_steps=per_iter, logger=logger, iter_num=it + 1, log_writer=None)
        trainer.scale_up_eta(AUTHORS["lambda_"])
    seconds = time.perf_counter() - t0
    torch.save({"actor": trainer.actor.state_dict(), "critic": trainer.critic_target.state_dict()}, s["weights"])
    write_json(s["done"], dict(
        steps=trainer.step, seconds=seconds, seconds_per_step=seconds / max(trainer.step, 1), threads=s["threads"],
        torch=torch.__version__, state_dim=int(state_dim), act_dim=int(act_dim), trajectories=len(trajectories),
        rows=int(sum(traj_lens)), max_return=float(max_return), state_mean=state_mean.astype(np.float32).tolist(),
        state_std=state_std.astype(np.float32).tolist(),
        final_losses={k: logger.last.get(k) for k in ["BC Loss", "QL Loss", "Critic Loss", "Actor Loss"]},
    ))


# ---------------------------------------------------------------------------------------------
# Adapter: the authors' networks as a preflab policy bundle


def port_of(s, model, critic, state_dim, act_dim):
    """The authors' weights copied into scripts/dtr_torch.py's port (whose dt_names and
    critic_names give preflab's names and layouts)."""
    import torch

    sys.path.insert(0, HERE)
    import dtr_torch

    port = dtr_torch.DecisionTransformer(state_dim, act_dim, s["embed"], s["layers"], s["heads"], 4 * s["embed"],
                                         AUTHORS["max_ep_len"])
    qs = dtr_torch.Critic(state_dim + act_dim, s["embed"], 3)
    pairs = [(port.embed_timestep, model.embed_timestep), (port.embed_return, model.embed_return),
             (port.embed_state, model.embed_state), (port.embed_action, model.embed_action),
             (port.embed_ln, model.embed_ln), (port.ln_f, model.transformer.ln_f),
             (port.predict_action, model.predict_action[0])]
    for blk, h in zip(port.blocks, model.transformer.h, strict=True):
        pairs += [(blk.ln_1, h.ln_1), (blk.c_attn, h.attn.c_attn), (blk.attn_proj, h.attn.c_proj), (blk.ln_2, h.ln_2),
                  (blk.c_fc, h.mlp.c_fc), (blk.mlp_proj, h.mlp.c_proj)]
    for head, theirs in [(qs.q1, critic.q1_model), (qs.q2, critic.q2_model)]:
        linears = [m for m in theirs if isinstance(m, torch.nn.Linear)]
        if len(linears) != len(head.layers) + 1:
            sys.exit("authors_peer.py: the authors' Critic is not 3 hidden layers + output")
        pairs += list(zip(list(head.layers) + [head.out], linears))
    with torch.no_grad():
        for ours, theirs in pairs:
            for name in ["weight", "bias"] if hasattr(ours, "bias") else ["weight"]:
                src = getattr(theirs, name)
                dst = getattr(ours, name)
                if dst.shape != src.shape:
                    sys.exit(f"authors_peer.py: shape mismatch {type(ours).__name__}.{name}: {dst.shape} vs {src.shape}")
                dst.copy_(src)
    return port, qs, dtr_torch


def bundle_json(s, t, critic_shape, selection, lineage):
    return {
        "format": "preflab-policy", "version": 1, "algo": "dtr", "obs_dim": t["state_dim"], "act_dim": t["act_dim"],
        "steps": t["steps"], "lineage": lineage,
        "policy": {
            "kind": "decision-transformer",
            "architecture": {
                "obs_dim": t["state_dim"], "act_dim": t["act_dim"], "embed_dim": s["embed"], "n_layer": s["layers"],
                "n_head": s["heads"], "n_inner": 4 * s["embed"], "max_ep_len": AUTHORS["max_ep_len"],
                "dropout": AUTHORS["dropout"], "layer_norm_eps": 1e-5, "state_head": False,
            },
            "critic": critic_shape,
            "inference": {
                "state_mean": t["state_mean"], "state_std": t["state_std"], "max_return": t["max_return"],
                "rtg_scale": AUTHORS["scale"], "rtg_multipliers": AUTHORS["multipliers"], "rtg_rule": "multiple",
                "selection": selection, "copies_per_target": AUTHORS["copies"], "rtg_noise": AUTHORS["rtg_noise"],
                "rtg_decrement_steps": AUTHORS["max_ep_len"], "context_len": s["K"], "max_ep_len": AUTHORS["max_ep_len"],
                "action_scale": s["action_scale"],
            },
        },
        "weights": {
            "actor": "actor.safetensors", "critic": "critic.safetensors",
            "layout": "burn module paths; Linear weights are [in, out] (y = x @ W + b); LayerNorm gamma/beta; "
                      "attention c_attn columns are q | k | v, each split into heads of embed_dim / n_head",
        },
    }


def replay_env(steps):
    """An env for their evaluate_episode_rtg that plays back a preflab MCAP episode."""
    import numpy as np

    class Replay:
        def __init__(self):
            self.t = 0

        def reset(self):
            self.t = 0
            return np.asarray(steps[0]["observation"], np.float64)

        def step(self, action):
            self.t += 1
            done = self.t >= len(steps)
            obs = steps[min(self.t, len(steps) - 1)]["observation"]
            return np.asarray(obs, np.float64), float(steps[self.t - 1]["reward"]), done, {}

    return Replay()


def stage_adapt(s):
    """Writes the bundles and runs the three adapter checks (see the module doc)."""
    import numpy as np
    import torch
    from safetensors.numpy import save_file

    torch.set_num_threads(s["threads"])
    sys.path.insert(0, s["authors"])
    t = read_json(s["train"])
    O, A = t["state_dim"], t["act_dim"]
    model, critic = authors_model(s, O, A)
    saved = torch.load(s["weights"], map_location="cpu", weights_only=True)
    model.load_state_dict(saved["actor"])
    critic.load_state_dict(saved["critic"])
    model.eval()
    critic.eval()
    port, qs, dtr_torch = port_of(s, model, critic, O, A)
    port.eval()

    # 1. The port's forward vs theirs, on a fixed random batch with left padding.
    g = torch.Generator().manual_seed(0)
    B, K = 8, s["K"]
    x_s = torch.randn(B, K, O, generator=g)
    x_a = torch.rand(B, K, A, generator=g) * 2 - 1
    x_r = torch.randn(B, K, 1, generator=g)
    x_t = torch.randint(0, AUTHORS["max_ep_len"], (B, K), generator=g)
    x_m = torch.ones(B, K)
    for b in range(B):
        x_m[b, : b % K] = 0
    with torch.no_grad():
        theirs = model.forward(x_s, x_a, torch.zeros(B, K, 1), None, returns_to_go=x_r, timesteps=x_t,
                               attention_mask=x_m.long())[1]
        ours = port(x_s, x_a, x_r, x_t, x_m)
        real = x_m > 0
        port_diff = float((theirs - ours)[real].abs().max())
        sa_s, sa_a = x_s.reshape(-1, O), x_a.reshape(-1, A)
        q_theirs = torch.cat(critic(sa_s, sa_a), 1)
        sa = torch.cat([sa_s, sa_a], 1)
        q_ours = torch.cat([qs.q1(sa), qs.q2(sa)], 1)
        critic_diff = float((q_theirs - q_ours).abs().max() / (1 + q_theirs.abs().max()))

    # The bundles: the authors' inference (softmax over 50) and an argmax copy for the check.
    actor_w = dtr_torch.values(dtr_torch.dt_names(port))
    critic_w = dtr_torch.values(dtr_torch.critic_names(qs))
    lineage = {"dataset": s["dataset"], "dataset_sha256": sha256(s["dataset"]), "labels_sha256": s["labels_sha256"],
               "reward_model": s["reward_model"], "normalization": "ensemble",
               "preflab_version": "authors' code (TU2021/DTR) via scripts/authors_peer.py"}
    shape = {"hidden": s["embed"], "depth": 3, "activation": "mish"}
    for folder, selection in [(s["bundle"], "softmax"), (s["bundle_argmax"], "argmax")]:
        tmp = folder + ".partial"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        save_file(actor_w, os.path.join(tmp, "actor.safetensors"))
        save_file(critic_w, os.path.join(tmp, "critic.safetensors"))
        write_json(os.path.join(tmp, "policy.json"), bundle_json(s, t, shape, selection, lineage))
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)

    # 2. The file, run by NumPy as preflab reads it (scripts/bundle_forward.py).
    import bundle_forward
    from safetensors.numpy import load_file

    w = load_file(os.path.join(s["bundle"], "actor.safetensors"))
    arch = read_json(os.path.join(s["bundle"], "policy.json"))["policy"]["architecture"]
    np_out = bundle_forward.dt_forward(w, arch, x_r.numpy(), x_s.numpy(), x_a.numpy(), x_t.numpy(), x_m.numpy())
    file_diff = float(np.abs(np_out - theirs.numpy())[real.numpy()].max())
    say(f"adapter: port {port_diff:.2e}, critic {critic_diff:.2e} (relative), bundle file {file_diff:.2e}")

    # 3. preflab's own actions on one episode, replayed through their inference loop.
    mcap_dir = os.path.join(os.path.dirname(s["bundle"]), "check-mcap")
    shutil.rmtree(mcap_dir, ignore_errors=True)
    pf = Preflab(s["preflab"], s["threads"])
    pf.json("eval", "--policy", s["bundle_argmax"], "--env", s["env"], "--episodes", 1, "--seed", s["eval_seed"],
            "--mcap", mcap_dir)
    from mcap.reader import make_reader

    with open(os.path.join(mcap_dir, "episode-0000.mcap"), "rb") as f:
        steps = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/rollout/step"])]
    from decision_transformer.evaluation.evaluate_episodes import evaluate_episode_rtg

    low, high = np.asarray(s["low"], np.float32), np.asarray(s["high"], np.float32)
    taken = [to_unit(np.asarray(st["action"], np.float32), low, high) for st in steps]
    record = []
    original = type(model).get_action

    def teacher_forced(critic_, *args, **kwargs):
        # Their get_action (noise off, argmax for the softmax draw); preflab's action is what
        # their loop then steps with and feeds back, so each step checks one decision.
        seen = {}

        def q_min(state, action):
            q = type(critic_).q_min(critic_, state, action)
            seen["a"], seen["q"] = action.detach().numpy().copy(), q.detach().reshape(-1).numpy().copy()
            return q

        critic_.q_min = q_min
        try:
            def argmax(probs, n):
                seen["i"] = int(probs.argmax())
                return probs.argmax().reshape(1)

            with patched(torch, randn_like=torch.zeros_like, multinomial=argmax):
                a = original(model, critic_, *args, **kwargs).reshape(-1).numpy().copy()
        finally:
            del critic_.q_min
        i = len(record)
        ref = taken[min(i, len(taken) - 1)]
        # preflab's action must be one of their candidates (within tol), and that candidate
        # their argmax or one whose Q is within float32 noise (1e-5 relative) of it.
        q, cands = seen["q"], seen["a"]
        nearest = int(np.argmin(np.abs(cands - ref).max(axis=1)))
        top = seen["i"]  # their pick: the argmax of softmax(Q)
        same = float(np.abs(cands[nearest] - cands[top]).max()) <= s["tol"]
        gap = 0.0 if same else float((q.max() - q[nearest]) / (1 + abs(q.max())))
        record.append(dict(diff=float(np.abs(cands[nearest] - ref).max()), argmax_diff=float(np.abs(a - ref).max()),
                           flip=not same, gap=gap))
        return torch.from_numpy(ref).reshape(1, -1)

    model.get_action = teacher_forced
    targets = [c * t["max_return"] / AUTHORS["scale"] for c in AUTHORS["multipliers"]]
    evaluate_episode_rtg(replay_env(steps), O, A, model, critic, reward_model=None, max_ep_len=AUTHORS["max_ep_len"],
                         scale=AUTHORS["scale"], target_return=targets, mode="normal",
                         state_mean=np.asarray(t["state_mean"], np.float32),
                         state_std=np.asarray(t["state_std"], np.float32), device="cpu")
    n = min(len(record), len(steps))
    rec = record[:n]
    check = dict(port_max_abs_diff=port_diff, critic_max_rel_diff=critic_diff, file_max_abs_diff=file_diff,
                 preflab_max_abs_diff=max(r["diff"] for r in rec), preflab_steps=n,
                 preflab_other_choice_steps=sum(r["flip"] for r in rec),
                 preflab_other_choice_max_q_gap=max(r["gap"] for r in rec),
                 same_choice_max_abs_diff=max([r["argmax_diff"] for r in rec if not r["flip"]], default=0.0),
                 tol=s["tol"], q_tie=1e-5)
    bad = [k for k in ["port_max_abs_diff", "critic_max_rel_diff", "file_max_abs_diff", "preflab_max_abs_diff",
                       "same_choice_max_abs_diff"] if not check[k] <= s["tol"]]
    if not check["preflab_other_choice_max_q_gap"] <= check["q_tie"]:
        bad.append("preflab_other_choice_max_q_gap")
    write_json(s["check"] + (".failed" if bad else ""), check)
    if bad:
        sys.exit(f"authors_peer.py: ADAPTER CHECK FAILED ({', '.join(bad)} above {s['tol']:g}): {json.dumps(check)}")
    write_json(s["check"], check)


@contextlib.contextmanager
def patched(module, **attrs):
    old = {k: getattr(module, k) for k in attrs}
    for k, v in attrs.items():
        setattr(module, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(module, k, v)


STAGES = dict(reward=stage_reward, members=stage_members_from_preflab, trajectories=stage_trajectories,
              train=stage_train, adapt=stage_adapt)


def run_stage(name, settings, log):
    """Runs one authors' stage in a child Python (their modules use generic top-level names
    such as `utils` and `logger`, and each stage installs its own stubs)."""
    path = log[:-4] + ".args.json"
    write_json(path, settings)
    with open(log, "w") as f:
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "_stage", name, path], stdout=f,
                           stderr=subprocess.STDOUT, env=dict(os.environ, TQDM_DISABLE="1"))
    if r.returncode != 0:
        with open(log) as f:
            tail = f.read()[-4000:]
        sys.exit(f"authors_peer.py: the authors' {name} stage failed (log: {log}):\n{tail}")


# ---------------------------------------------------------------------------------------------
# Diagnostics and the table


def reward_diagnostics(data_dir, authors_pkl):
    """Pearson correlations, on the q-learning rows, of both sides' ensemble-normalized rewards
    with each other and with the ground truth."""
    import h5py
    import numpy as np

    with h5py.File(os.path.join(data_dir, "relabeled.hdf5"), "r") as h5:
        rows = qlearning_rows(h5)
        ours = np.asarray(h5["rewards"][:], np.float64).reshape(-1)[rows]
        gt = np.asarray(h5["infos/ground_truth_rewards"][:], np.float64).reshape(-1)[rows]
    with open(authors_pkl, "rb") as f:
        d = pickle.load(f)
    ens = np.asarray(d["rewards_ensembles"], np.float64)
    theirs = ((ens - ens.mean(1, keepdims=True)) / ens.std(1, keepdims=True)).mean(0)
    if theirs.shape != ours.shape:
        return {"note": f"row counts differ: authors {theirs.shape[0]}, preflab {ours.shape[0]}"}
    c = lambda x, y: float(np.corrcoef(x, y)[0, 1])
    return dict(rows=int(len(rows)), authors_vs_preflab=c(theirs, ours), authors_vs_ground_truth=c(theirs, gt),
                preflab_vs_ground_truth=c(ours, gt))


def summarize(per_seed):
    import numpy as np

    means = [r["eval"]["normalized_score_mean"] for r in per_seed]
    stds = [r["eval"]["normalized_score_std"] or 0.0 for r in per_seed]
    out = dict(score_mean=float(np.mean(means)), episode_std=float(np.mean(stds)),
               seed_std=float(np.std(means, ddof=1)) if len(means) > 1 else None, per_seed=means,
               return_mean=float(np.mean([r["eval"]["return_mean"] for r in per_seed])),
               seconds_per_step=float(np.mean([r["seconds_per_step"] for r in per_seed])),
               train_seconds=float(np.mean([r["train_seconds"] for r in per_seed])))
    return out


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "_stage":
        return STAGES[sys.argv[2]](read_json(sys.argv[3]))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--authors", required=True, help="a checkout of TU2021/DTR (git archive of the mirror)")
    p.add_argument("--preflab", default=os.path.join(REPO, "target", "release", "preflab"), help="the preflab binary")
    p.add_argument("--dataset", default="maze-medium-stitch", choices=sorted(DATASETS),
                   help="a built-in dataset of `preflab bench paper` (or give --env and --policy)")
    p.add_argument("--env", help="environment (overrides --dataset's)")
    p.add_argument("--policy", help="behaviour policy of `dataset generate` (overrides --dataset's)")
    p.add_argument("--dataset-steps", type=int, help="transitions to generate (default: the dataset's)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the dataset and the labels")
    p.add_argument("--queries", type=int, default=500, help="oracle-labeled pairs")
    p.add_argument("--len", type=int, default=50, help="segment length of a pair")
    p.add_argument("--reward-source", choices=["authors", "preflab"], default="authors",
                   help="authors: their reward learning on the exported labels; preflab: their DT on preflab's "
                        "ensemble members (isolates the policy learning)")
    p.add_argument("--steps", type=int, default=10_000, help="gradient steps of each side")
    p.add_argument("--iters", type=int, default=50,
                   help="the authors' iterations (max_iters; the cosine LR steps once per iteration): steps/iters "
                        "steps each; preflab gets lr_stages=iters")
    p.add_argument("--seeds", type=int, default=1, help="training seeds 0..N-1 per side")
    p.add_argument("--seed", type=int, action="append", metavar="N",
                   help="train only seed N (repeatable; instead of --seeds' 0..N-1): two invocations with other "
                        "--seed values can share one --out, one per core")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per trained policy")
    p.add_argument("--eval-seed", type=int, default=1_000_000, help="environment seed of the first episode")
    p.add_argument("--embed", type=int, default=128, help="embed_dim (n_inner = 4x, critic width = embed, as theirs)")
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--k", type=int, default=10, help="context length K")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--eta", type=float, default=1.0, help="eta_max (their --eta)")
    p.add_argument("--preflab-preset", default="d4rl-paper",
                   help="preflab's preset (d4rl-paper: the authors' schedules and 1000-row chunks)")
    p.add_argument("--preflab-set", action="append", default=[], metavar="NAME=VALUE",
                   help="more `--set` for preflab train (repeatable)")
    p.add_argument("--adapter-tol", type=float, default=1e-5, help="largest allowed adapter difference")
    p.add_argument("--threads", type=int, default=2, help="torch threads and RAYON_NUM_THREADS for preflab")
    p.add_argument("--out", default="authors-peer", help="working folder (resumable)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--results", help="also write each side's run as a record of the committed results table "
                   "(DIR/peer/<dataset>/, read by `preflab bench report`); use --episodes 50 --eval-seed 2000000, "
                   "the table's final evaluation")
    a = p.parse_args()
    check_packages()

    env, policy, default_steps = DATASETS[a.dataset]
    a.env, a.policy = a.env or env, a.policy or policy
    a.dataset_steps = a.dataset_steps or default_steps
    if a.steps % a.iters:
        if a.steps < a.iters:
            a.iters = a.steps
        else:
            p.error(f"--steps {a.steps} is not a multiple of --iters {a.iters}")
    if a.embed % a.heads:
        p.error("--embed must be a multiple of --heads")
    if a.seed and any(x < 0 for x in a.seed):
        p.error("--seed must be at least 0")
    seeds = sorted(set(a.seed)) if a.seed else list(range(a.seeds))
    authors = os.path.abspath(a.authors)
    for f in ["experiment.py", "decision_transformer/models/ql_DT.py", "decision_transformer/training/ql_trainer.py",
              "reward_learning/rlhf/train_reward_model.py", "D4RL/create_dataset_pref.py"]:
        if not os.path.exists(os.path.join(authors, f)):
            sys.exit(f"authors_peer.py: {authors} is not a TU2021/DTR checkout (no {f}); make one with\n"
                     "  git -C DTR_CLONE archive HEAD | tar -x -C DIR   (DTR_CLONE: a clone of TU2021/DTR)")
    if not os.access(a.preflab, os.X_OK):
        sys.exit(f"authors_peer.py: no preflab binary at {a.preflab} (cargo build --release, or --preflab)")
    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    # What the outputs depend on; a folder made with other settings is refused.
    settings = dict(env=a.env, policy=a.policy, dataset_steps=a.dataset_steps, data_seed=a.data_seed,
                    queries=a.queries, len=a.len, reward_source=a.reward_source, steps=a.steps, iters=a.iters,
                    embed=a.embed, layers=a.layers, heads=a.heads, K=a.k, batch=a.batch, eta=a.eta,
                    preflab_preset=a.preflab_preset, preflab_set=a.preflab_set)
    sp = os.path.join(out, "settings.json")
    if os.path.exists(sp) and read_json(sp) != settings:
        sys.exit(f"authors_peer.py: {out} holds a run with other settings ({sp}); choose a new --out")
    write_json(sp, settings)
    # The shared inputs (dataset, labels, both rewards, trajectories) are made once per folder;
    # an invocation training other seeds in the same folder waits here until they exist.
    lock = open(os.path.join(out, "inputs.lock"), "w")
    fcntl.flock(lock, fcntl.LOCK_EX)
    tp = os.path.join(out, "times.json")
    times = read_json(tp) if os.path.exists(tp) else {}
    save_times = lambda: write_json(tp, times)

    pf = Preflab(os.path.abspath(a.preflab), a.threads)
    spec = env_spec(pf, a.env)
    low, high = action_bounds(spec)
    unit = all(x == -1 for x in low) and all(x == 1 for x in high)
    action_scale = None if unit else {"low": low, "high": high}
    data = os.path.join(out, "data")
    say(f"[1/4] inputs in {data} (dataset {a.env}/{a.policy}, {a.dataset_steps} steps; {a.queries} oracle labels)")
    labels_dir, label_file, num = prepare(a, pf, data, times)
    save_times()

    adir = os.path.join(out, "authors")
    os.makedirs(adir, exist_ok=True)
    pkl = os.path.join(adir, f"{a.env}_offline_pref.pkl")
    traj = os.path.join(adir, "trajectories.pkl")
    base = dict(authors=authors, env=a.env, dataset=os.path.join(data, "dataset.hdf5"), low=low, high=high,
                threads=a.threads, preflab=pf.binary)
    reward_done = os.path.join(adir, "reward.done.json")
    say(f"[2/4] authors' reward ({a.reward_source}) and trajectories in {adir}")
    if not os.path.exists(reward_done):
        t0 = time.perf_counter()
        stage = "reward" if a.reward_source == "authors" else "members"
        run_stage(stage, dict(base, num_query=num, len=a.len, data_dir=os.path.dirname(labels_dir),
                              work=os.path.join(adir, "reward-work"), pkl=pkl, done=reward_done,
                              relabeled=os.path.join(data, "relabeled.hdf5")), os.path.join(adir, f"{stage}.log"))
        times["authors reward train + relabel"] = time.perf_counter() - t0
        save_times()
    if not os.path.exists(traj):
        t0 = time.perf_counter()
        run_stage("trajectories", dict(base, pkl=pkl, out=traj), os.path.join(adir, "trajectories.log"))
        times["authors trajectories"] = time.perf_counter() - t0
        save_times()
    reward_info = read_json(reward_done)
    fcntl.flock(lock, fcntl.LOCK_UN)
    lock.close()

    net = dict(embed=a.embed, layers=a.layers, heads=a.heads, K=a.k, batch=a.batch, steps=a.steps, iters=a.iters,
               eta=a.eta)
    results = {"authors": [], "preflab": []}
    checks = []
    for seed in seeds:
        # A side recorded by an earlier invocation (on this machine or another) is not trained
        # again: its record is the result, and the other side still runs.
        recorded = {side: bool(a.results) and os.path.exists(record_path(a, settings, side, seed)) for side in PEER_METHODS}
        if all(recorded.values()):
            say(f"seed {seed}: both sides are recorded in {a.results}; skipped")
            continue
        if recorded["authors"]:
            say(f"seed {seed}: the authors' side is recorded in {a.results}; only preflab's is trained")
        else:
            train_authors(a, pf, settings, seed, adir, base, net, traj, action_scale, labels_dir, label_file,
                          reward_info, results, checks)
        if recorded["preflab"]:
            say(f"seed {seed}: preflab's side is recorded in {a.results}; not trained again")
            continue

        run = os.path.join(out, "preflab", f"seed{seed}")
        summary = preflab_train(pf, a, data, run, seed)
        ev = evaluate(pf, run, a, os.path.join(out, "preflab", f"eval-seed{seed}.json"))
        pol = read_json(os.path.join(run, "policy", "policy.json"))
        if a.results:
            write_record(a, pf, settings, "preflab", seed, ev, summary["seconds"])
        results["preflab"].append(dict(seed=seed, eval=ev, seconds_per_step=summary["seconds"] / max(summary["steps"], 1),
                                       train_seconds=summary["seconds"], final_losses=summary.get("final_losses"),
                                       max_return=pol["policy"]["inference"]["max_return"],
                                       busy_before=read_optional(os.path.join(run, "busy.json")).get("busy_before")))
    save_times()
    if not results["authors"] and not results["preflab"]:
        say("every seed was recorded before: nothing to report here (`preflab bench report` reads the records)")
        return
    if [r["seed"] for r in results["authors"]] != [r["seed"] for r in results["preflab"]]:
        say("one side of some seed was recorded before: no paired report here (`preflab bench report` pairs the records)")
        return
    diag = reward_diagnostics(data, pkl)
    report(a, seeds, results, checks, diag, times, reward_info)


def train_authors(a, pf, settings, seed, adir, base, net, traj, action_scale, labels_dir, label_file, reward_info,
                  results, checks):
    """The authors' side of one seed: their DTR trained, its weights adapted into a preflab
    bundle (checked against their forward pass), evaluated by preflab's evaluator, recorded."""
    d = os.path.join(adir, f"seed{seed}")
    os.makedirs(d, exist_ok=True)
    s = dict(base, **net, seed=seed, trajectories=traj, weights=os.path.join(d, "weights.pt"),
             done=os.path.join(d, "train.json"))
    if not os.path.exists(s["done"]):
        say(f"[3/4] authors' DTR, seed {seed}: {a.steps} steps (embed {a.embed}, {a.layers} layers, K {a.k}, "
            f"batch {a.batch})")
        busy = busy_share()
        run_stage("train", s, os.path.join(d, "train.log"))
        write_json(s["done"], dict(read_json(s["done"]), busy_before=busy))
    t = read_json(s["done"])
    s = dict(s, train=s["done"], bundle=os.path.join(d, "bundle"), bundle_argmax=os.path.join(d, "bundle-argmax"),
             check=os.path.join(d, "adapter-check.json"), tol=a.adapter_tol, eval_seed=a.eval_seed,
             action_scale=action_scale, labels_sha256=sha256(os.path.join(labels_dir, label_file)),
             reward_model=reward_info["reward_model"])
    if not os.path.exists(s["check"]):
        run_stage("adapt", s, os.path.join(d, "adapt.log"))
    checks.append(read_json(s["check"]))
    ev = evaluate(pf, s["bundle"], a, os.path.join(d, "eval.json"))
    if a.results:
        write_record(a, pf, settings, "authors", seed, ev, t["seconds"])
    results["authors"].append(dict(seed=seed, eval=ev, seconds_per_step=t["seconds_per_step"],
                                   train_seconds=t["seconds"], final_losses=t["final_losses"],
                                   max_return=t["max_return"], trajectories=t["trajectories"],
                                   busy_before=t.get("busy_before")))


# The two sides as columns of the results table (`preflab bench report`, suite "peer").
PEER_METHODS = {"authors": "DTR authors", "preflab": "DTR preflab"}


def slug(name):
    """results.rs's slug: lowercase ASCII letters and digits, everything else '-'."""
    return "".join(c.lower() if c.isascii() and c.isalnum() else "-" for c in name)


def record_inputs(a, settings, side, seed):
    """What decides one side's run, and its SHA-256."""
    inputs = dict(suite="peer", dataset=a.dataset, method=PEER_METHODS[side], side=side, seed=seed,
                  settings=settings, final_eval=dict(episodes=a.episodes, seed=a.eval_seed),
                  script="scripts/authors_peer.py")
    text = json.dumps(inputs, separators=(",", ":"), sort_keys=True)
    return inputs, hashlib.sha256(text.encode()).hexdigest()


def record_path(a, settings, side, seed):
    _, digest = record_inputs(a, settings, side, seed)
    return os.path.join(a.results, "peer", slug(a.dataset), f"{slug(PEER_METHODS[side])}-seed{seed}-{digest[:12]}.json")


def write_record(a, pf, settings, side, seed, ev, train_seconds):
    """One side's run as a RunRecord (src/cli/bench/results.rs) under --results: the inputs
    are the script's settings, the side and the final evaluation's protocol; a record whose
    inputs are the same is the same run."""
    method = PEER_METHODS[side]
    inputs, digest = record_inputs(a, settings, side, seed)
    path = record_path(a, settings, side, seed)
    if os.path.exists(path):
        return
    n = ev["episodes"]
    returns = ev.get("returns") or []
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    commit = subprocess.run(["git", "-C", repo, "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", repo, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                           text=True).stdout.strip()
    version = subprocess.run([pf.binary, "--version"], capture_output=True, text=True).stdout.split()[-1:] or ["?"]
    model = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    record = dict(
        suite="peer", dataset=a.dataset, method=method, seed=seed, steps=a.steps, protocol="steps",
        config_hash=digest, inputs=inputs, commit=commit + ("-dirty" if dirty else ""), preflab_version=version[0],
        curve=[], final_eval=dict(episodes=n, seed=ev["seed"], score=ev["normalized_score_mean"], se=ev.get("normalized_score_se"),
                                  return_mean=ev["return_mean"], seconds=ev.get("seconds") or 0.0),
        train_seconds=train_seconds, eval_seconds=0.0, machine=f"{model}, {os.cpu_count()} cores",
        finished_unix=int(time.time()),
    )
    assert len(returns) in (0, n)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json(path, record)
    say(f"record {path}")


def preflab_train(pf, a, data, run, seed):
    rj = os.path.join(run, "run.json")
    if os.path.exists(rj) and isinstance(read_json(rj).get("summary"), dict):
        return read_json(rj)["summary"]
    say(f"[4/4] preflab DTR, seed {seed}: {a.steps} steps")
    os.makedirs(run, exist_ok=True)
    write_json(os.path.join(run, "busy.json"), dict(busy_before=busy_share()))
    sets = [f"embed_dim={a.embed}", f"n_layer={a.layers}", f"n_head={a.heads}", f"n_inner={4 * a.embed}",
            f"context_len={a.k}", f"batch_size={a.batch}", f"critic_hidden={a.embed}", "critic_depth=3",
            f"eta_max={a.eta}", f"lr_stages={a.iters}", "rtg_rule=multiple", *a.preflab_set]
    args = ["train", "--algo", "dtr", "--dataset", os.path.join(data, "relabeled.hdf5"), "--env", a.env, "--steps",
            a.steps, "--seed", seed, "--out", run, "--preset", a.preflab_preset, "--eval-every", 0,
            "--checkpoint-every", a.steps, "--log-every", max(1, a.steps // 100)]
    for x in sets:
        args += ["--set", x]
    return pf.json(*args, log=os.path.join(data, "preflab.log"))


def evaluate(pf, policy, a, path):
    if os.path.exists(path):
        ev = read_json(path)
        if ev.get("episodes") == a.episodes and ev.get("seed") == a.eval_seed:
            return ev
    ev = pf.json("eval", "--policy", policy, "--env", a.env, "--episodes", a.episodes, "--seed", a.eval_seed)
    ev = {k: ev.get(k) for k in ["episodes", "return_mean", "return_std", "normalized_score_mean",
                                  "normalized_score_std", "normalized_score_se", "returns", "seconds"]}
    ev["seed"] = a.eval_seed
    write_json(path, ev)
    return ev


def report(a, seeds, results, checks, diag, times, reward_info):
    sums = {side: summarize(rs) for side, rs in results.items()}
    side_time = {
        "authors": times.get("authors reward train + relabel", 0) + times.get("authors trajectories", 0)
        + sum(r["train_seconds"] for r in results["authors"]),
        "preflab": times.get("preflab reward train", 0) + times.get("preflab relabel", 0)
        + sum(r["train_seconds"] for r in results["preflab"]),
    }
    worst = {k: max(c.get(k, 0.0) for c in checks) for k in ["port_max_abs_diff", "file_max_abs_diff", "preflab_max_abs_diff",
                                                     "same_choice_max_abs_diff", "preflab_other_choice_max_q_gap"]}
    x, y = sums["authors"], sums["preflab"]
    # `seeds` are those this invocation was asked for; `seeds_run` those it trained: a seed
    # recorded by an earlier one is skipped and is not in `results` (`preflab bench report`
    # reads every seed's record).
    seeds_run = [r["seed"] for r in results["authors"]]
    n = len(seeds_run)
    if n > 1:
        se = math.sqrt((x["seed_std"] ** 2 + y["seed_std"] ** 2) / n)
        noise = "the seeds' standard error"
    else:
        se = math.sqrt((x["episode_std"] ** 2 + y["episode_std"] ** 2) / a.episodes)
        noise = "the episodes' standard error (one seed: no seed noise measured)"
    delta = y["score_mean"] - x["score_mean"]
    out = dict(dataset=a.dataset, env=a.env, policy=a.policy, steps=a.steps, seeds=seeds_run, episodes=a.episodes,
               network=dict(embed=a.embed, layers=a.layers, heads=a.heads, K=a.k, batch=a.batch),
               reward_source=a.reward_source, authors_reward_model=reward_info["reward_model"],
               preflab_preset=a.preflab_preset, threads=a.threads, sides=sums, results=results,
               adapter=dict(worst, tol=a.adapter_tol, per_seed=checks), rewards=diag, stage_seconds=times,
               side_seconds=side_time, difference=dict(preflab_minus_authors=delta, standard_error=se,
                                                       beyond_two_se=abs(delta) > 2 * se, noise=noise))
    if a.json:
        print(json.dumps(out, indent=1))
        return
    path = ("their reward learning on the exported Uni-RLHF labels" if a.reward_source == "authors"
            else "their DT on preflab's reward members (--reward-source preflab)")
    print(f"\n{a.dataset} ({a.env}, {a.policy}): {a.steps} steps, embed {a.embed} x {a.layers} layers, {a.heads} heads, "
          f"K {a.k}, batch {a.batch}; seed(s) {', '.join(map(str, seeds_run))} x {a.episodes} "
          f"episodes; {a.threads} threads" + (" (the other seeds were recorded before: `preflab bench report`)"
                                              if n < len(seeds) else ""))
    print(f"authors' side: {path}; preflab: --preset {a.preflab_preset}")
    print(f"\n{'side':<9} | {'normalized score':>24} | {'return':>9} | {'s/step':>7} | {'train s':>8} | {'side total s':>12}")
    for side in ["authors", "preflab"]:
        v = sums[side]
        spread = f"± {v['episode_std']:.1f} ep" + (f", ± {v['seed_std']:.1f} seeds" if v["seed_std"] is not None else "")
        print(f"{side:<9} | {v['score_mean']:>7.1f} {spread:<16} | {v['return_mean']:>9.2f} | "
              f"{v['seconds_per_step']:>7.4f} | {v['train_seconds']:>8.1f} | {side_time[side]:>12.1f}")
    print(f"\npreflab − authors: {delta:+.1f} (2 × {noise}: {2 * se:.1f}) -> "
          + ("beyond the noise: look at the diagnostics below" if abs(delta) > 2 * se else "within the noise"))
    print(f"time per step: preflab / authors = {y['seconds_per_step'] / x['seconds_per_step']:.2f}")
    other = sum(c.get("preflab_other_choice_steps", 0) for c in checks)
    print(f"adapter (max |difference|, tol {a.adapter_tol:g}): port {worst['port_max_abs_diff']:.2e}, "
          f"bundle file {worst['file_max_abs_diff']:.2e}; preflab's actions over "
          f"{sum(c['preflab_steps'] for c in checks)} replayed steps: {worst['preflab_max_abs_diff']:.2e} from one of "
          f"their candidates, {worst['same_choice_max_abs_diff']:.2e} from their pick where both pick the same one "
          f"({other} steps picked another whose Q is within {worst['preflab_other_choice_max_q_gap']:.1e} of the best)")
    if "authors_vs_preflab" in diag:
        print(f"rewards (Pearson over {diag['rows']} rows): authors vs preflab {diag['authors_vs_preflab']:.3f}; "
              f"vs ground truth: authors {diag['authors_vs_ground_truth']:.3f}, preflab {diag['preflab_vs_ground_truth']:.3f}")
    mr = lambda side: ", ".join(f"{r['max_return']:.2f}" for r in results[side])
    print(f"max path return (EN units): authors {mr('authors')}; preflab {mr('preflab')}")
    fl = results["authors"][0]["final_losses"]
    pl = results["preflab"][0]["final_losses"] or {}
    print(f"seed {seeds_run[0]} losses: authors (mean of the last iteration) bc {fl['BC Loss']:.4f} critic {fl['Critic Loss']:.4f}; "
          f"preflab (last step) bc {pl.get('bc', float('nan')):.4f} critic {pl.get('critic', float('nan')):.4f}")
    print("stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    busy = [r["busy_before"] for rs in results.values() for r in rs if r.get("busy_before") is not None]
    if busy and max(busy) > 0.2:
        print(f"warning: up to {100 * max(busy):.0f}% of the CPUs were busy with other work just before a timed "
              "training: the times per step are not a measurement")


if __name__ == "__main__":
    main()

"""preflab's Gymnasium worker: runs a batch of one Gymnasium environment for preflab.

preflab starts it as `python -c <this file> <env id> <batch size>` (the source is compiled
into the binary, src/envs/gym.rs) and talks to it over stdin/stdout in binary frames:

    frame   = u32 little-endian payload length, payload
    request = u8 op, op's arguments (little-endian)
    reply   = u8 status (0 ok, 1 error), then the op's answer or a UTF-8 message

The first reply, sent unasked, is the environment's description as UTF-8 JSON (or an error:
a missing package, an unknown id). Ops (n = batch size, d = observation size, a = action
size, nq/nv = MuJoCo's qpos/qvel sizes, g = geom count):

    1 RESET      n × u8 active, n × u64 seeds   -> n×d obs f64, n×(nq+nv) state f64
    2 STEP       n × u8 active, n×a actions f64 -> n×d obs, n reward f64, n u8 flags
                                                   (1 terminated, 2 truncated), n×(nq+nv) state
    3 SET_STATE  u32 env, nq+nv f64             -> d obs f64 (and a fresh step count)
    4 GEOMS      u32 m, m×nq qpos f64           -> m×g×12 f64: each geom's world position (3)
                                                   and rotation matrix (9, row-major)
    5 RENDER     u32 m, m×nq states f64         -> m×h×w×3 u8: the environment's own rgb_array
                                                   picture of each state, h×w as described
    6 SNAPSHOT   n × u8 which                   -> k×h×w×3 u8: the picture of each env picked
                                                   (k of them), as it is now

A MuJoCo environment's state is qpos ++ qvel and it is drawn by preflab from its geoms (op 4).
Any other environment with a box action space runs too ("mujoco": null in the description):
its state is the `state` array of its unwrapped env where it has one (classic control), nq
values and nv = 0, settable by op 3; it is drawn by its own renderer (ops 5 and 6), block-
averaged down to at most 160 pixels a side.

An inactive env (mask 0) is neither reset nor stepped and answers its last observation. The worker
exits when stdin closes, and (Linux) when preflab dies, through PR_SET_PDEATHSIG.
"""

import json
import os
import struct
import sys


def die_with_parent():
    """Asks Linux to kill this process when preflab exits, however it exits."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # not Linux: stdin's EOF still ends the worker
        pass


def read_exact(inp, n):
    buf = b""
    while len(buf) < n:
        chunk = inp.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def send(out, status, payload):
    out.write(struct.pack("<IB", len(payload) + 1, status))
    out.write(payload)
    out.flush()


def pip_line(module):
    pkg = {"gymnasium_robotics": "gymnasium-robotics"}.get(module, module)
    return f"pip install {pkg} (preflab is tested with the versions in scripts/requirements.txt)"


def main():
    die_with_parent()
    # The protocol owns the real stdout; anything a library prints (MuJoCo's C warnings go to
    # fd 1) is sent to stderr instead, which preflab keeps for error messages.
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    inp = sys.stdin.buffer
    env_id, n = sys.argv[1], int(sys.argv[2])

    try:
        import warnings

        warnings.simplefilter("ignore")
        import numpy as np
        import gymnasium as gym
    except ImportError as e:
        name = (e.name or str(e)).split(".")[0]
        send(out, 1, f"missing Python package {name!r}: {pip_line(name)}".encode())
        return
    try:
        import mujoco

        # MuJoCo's warnings go to stderr (preflab keeps its end), not to a MUJOCO_LOG.TXT in
        # whatever folder preflab was started from.
        mujoco.set_mju_user_warning(lambda msg: print(f"MuJoCo warning: {msg}", file=sys.stderr))
    except ImportError:
        mujoco = None  # only MuJoCo environments need it; they say so below

    if env_id not in gym.registry:
        try:
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        except ImportError:
            pass
    if env_id not in gym.registry:
        known = sorted(k for k in gym.registry if "-v" in k and "/" not in k)
        send(out, 1, f"unknown Gymnasium environment id {env_id!r} (Gymnasium {gym.__version__} knows "
             f"{len(known)}, e.g. {', '.join(known[:8])}; Adroit needs gymnasium-robotics)".encode())
        return

    def make():
        # MuJoCo environments are drawn from their geoms; the others by their own renderer,
        # which needs rgb_array mode (it renders only when asked).
        try:
            return gym.make(env_id, render_mode="rgb_array")
        except Exception:
            return gym.make(env_id)

    try:
        envs = [make() for _ in range(n)]
    except Exception as e:  # a missing optional dependency, a broken install
        send(out, 1, f"gymnasium.make({env_id!r}) failed: {type(e).__name__}: {e}".encode())
        return
    base = [e.unwrapped for e in envs]
    model = getattr(base[0], "model", None)
    is_mujoco = model is not None and hasattr(base[0], "set_state")
    if is_mujoco and mujoco is None:
        send(out, 1, f"missing Python package 'mujoco': {pip_line('mujoco')}".encode())
        return
    act_space = envs[0].action_space
    if not isinstance(act_space, gym.spaces.Box):
        send(out, 1, f"{env_id} has a {type(act_space).__name__} action space; preflab's policies act in a "
             "box of real numbers (a continuous-action environment, e.g. Pendulum-v1, "
             "MountainCarContinuous-v0)".encode())
        return
    def box(space):
        def side(v):
            return [None if not np.isfinite(x) else float(x) for x in np.asarray(v, np.float64).ravel()]
        return {"low": side(space.low), "high": side(space.high)}

    obs_space = envs[0].observation_space
    d, a = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    info = {
        "id": env_id,
        "batch": n,
        "gymnasium": gym.__version__,
        "mujoco": None,
        "observation_space": box(obs_space),
        "action_space": box(act_space),
        "max_episode_steps": envs[0].spec.max_episode_steps or 1000,
        "joints": [],
        "geoms": [],
        "nv": 0,
    }

    def f64(x):
        return np.ascontiguousarray(x, dtype="<f8").tobytes()

    if is_mujoco:
        nq, nv, g = model.nq, model.nv, model.ngeom

        def color(i):
            # MuJoCo: a geom's own rgba wins unless it is the default, then an untextured
            # material's colour applies (textures are not drawn).
            g, m = model.geom_rgba[i], model.geom_matid[i]
            if m >= 0 and np.allclose(g, [0.5, 0.5, 0.5, 1.0]) and (np.asarray(model.mat_texid[m]) < 0).all():
                return model.mat_rgba[m].tolist()
            return g.tolist()

        info.update({
            "mujoco": mujoco.__version__,
            "dt": float(base[0].dt),
            "nq": nq,
            "nv": nv,
            "joints": [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or "" for j in range(model.njnt)],
            "qpos0": model.qpos0.tolist(),
            "geoms": [
                {
                    "type": int(model.geom_type[i]),
                    "size": model.geom_size[i].tolist(),
                    "rgba": color(i),
                    "group": int(model.geom_group[i]),
                    "body": int(model.geom_bodyid[i]),
                    "aabb": model.geom_aabb[i].tolist(),
                }
                for i in range(g)
            ],
        })
        draw = mujoco.MjData(model)

        def state(i):
            return np.concatenate([base[i].data.qpos, base[i].data.qvel]).astype(np.float64)

        def set_state(i, s):
            base[i].set_state(s[:nq].copy(), s[nq:].copy())
            return base[i]._get_obs()

        def geoms(qpos):
            poses = np.empty((len(qpos), g, 12))
            for k, q in enumerate(qpos):
                draw.qpos[:] = q
                mujoco.mj_kinematics(model, draw)
                poses[k, :, :3] = draw.geom_xpos
                poses[k, :, 3:] = draw.geom_xmat
            return f64(poses)

        def pictures(states):
            raise ValueError("a MuJoCo environment is drawn from its geoms (op 4), not rendered")
    else:
        # The state of a classic-control environment: its `state` array, there after a reset.
        envs[0].reset(seed=0)
        probe = getattr(base[0], "state", None)
        try:
            probe = np.asarray(probe, np.float64).ravel() if probe is not None else None
        except (TypeError, ValueError):
            probe = None
        settable = probe is not None and probe.size > 0 and np.isfinite(probe).all()
        nq = int(probe.size) if settable else 0
        dtype = np.asarray(base[0].state).dtype if settable else None
        fps = (envs[0].metadata or {}).get("render_fps") or 30
        info.update({"dt": float(getattr(base[0], "dt", None) or getattr(base[0], "tau", None) or 1.0 / fps),
                     "nq": nq, "qpos0": probe.tolist() if settable else []})
        drawer = make()
        drawer.reset(seed=0)
        shape = None
        if getattr(drawer, "render_mode", None) == "rgb_array":
            try:
                first = np.asarray(drawer.render())
                if first.ndim == 3 and first.shape[2] >= 3:
                    shape = first.shape[:2]
            except Exception:
                shape = None
        k = max(1, -(-max(shape) // 160)) if shape else 1
        size = [shape[0] // k, shape[1] // k] if shape else None
        info["render"] = size

        def state(i):
            if not settable:
                return np.zeros(0)
            return np.asarray(base[i].state, np.float64).ravel()

        def observe(env, s):
            if hasattr(env, "_get_obs"):
                return env._get_obs()
            if hasattr(env, "_get_ob"):
                return env._get_ob()
            return s

        def set_state(i, s):
            if not settable:
                raise ValueError(f"{env_id} has no state array preflab can set")
            base[i].state = np.asarray(s, dtype).copy()
            return observe(base[i], base[i].state)

        def geoms(qpos):
            raise ValueError(f"{env_id} is not a MuJoCo environment: it has no geoms, its renderer draws it")

        def picture(env):
            # Block means of k×k pixels: thin lines stay visible, where striding drops them.
            img = np.asarray(env.render())[: size[0] * k, : size[1] * k, :3].astype(np.float64)
            img = img.reshape(size[0], k, size[1], k, 3).mean(axis=(1, 3))
            return np.clip(np.rint(img), 0, 255).astype(np.uint8).tobytes()

        def pictures(states):
            if size is None:
                raise ValueError(f"{env_id} cannot render rgb_array pictures")
            if not settable:
                raise ValueError(f"{env_id} has no state array preflab can set, so stored rows cannot be drawn")
            u = drawer.unwrapped
            chunks = []
            for s in states:
                u.state = np.asarray(s, dtype).copy()
                if hasattr(u, "last_u"):
                    u.last_u = None  # Pendulum draws the last torque; a stored row has none
                chunks.append(picture(drawer))
            return b"".join(chunks)

    send(out, 0, json.dumps(info).encode())
    last = [np.zeros(d) for _ in range(n)]

    while True:
        head = read_exact(inp, 4)
        if head is None:
            return
        (length,) = struct.unpack("<I", head)
        msg = read_exact(inp, length)
        if msg is None or length == 0:
            return
        op, body = msg[0], memoryview(msg)[1:]
        try:
            if op == 1:
                active, seeds = body[:n], struct.unpack(f"<{n}Q", body[n:])
                for i, s in enumerate(seeds):
                    if active[i]:
                        last[i] = np.asarray(envs[i].reset(seed=int(s))[0], np.float64).ravel()
                send(out, 0, f64(np.concatenate(last)) + f64(np.concatenate([state(i) for i in range(n)])))
            elif op == 2:
                active = body[:n]
                acts = np.frombuffer(body[n:], "<f8").reshape(n, a)
                rew, flags = np.zeros(n), bytearray(n)
                for i in range(n):
                    if not active[i]:
                        continue
                    act = acts[i].astype(act_space.dtype).reshape(act_space.shape)
                    o, r, term, trunc, _ = envs[i].step(act)
                    last[i] = np.asarray(o, np.float64).ravel()
                    rew[i] = float(r)
                    flags[i] = (1 if term else 0) | (2 if trunc else 0)
                send(
                    out, 0,
                    f64(np.concatenate(last)) + f64(rew) + bytes(flags)
                    + f64(np.concatenate([state(i) for i in range(n)])),
                )
            elif op == 3:
                (i,) = struct.unpack("<I", body[:4])
                s = np.frombuffer(body[4:], "<f8")
                envs[i].reset(seed=0)  # a fresh step count (TimeLimit), then the state
                last[i] = np.asarray(set_state(i, s), np.float64).ravel()
                send(out, 0, f64(last[i]))
            elif op == 4:
                (m,) = struct.unpack("<I", body[:4])
                send(out, 0, geoms(np.frombuffer(body[4:], "<f8").reshape(m, nq)))
            elif op == 5:
                (m,) = struct.unpack("<I", body[:4])
                send(out, 0, pictures(np.frombuffer(body[4:], "<f8").reshape(m, nq)))
            elif op == 6:
                if is_mujoco or size is None:
                    raise ValueError(f"{env_id} is not drawn by its renderer")
                send(out, 0, b"".join(picture(envs[i]) for i in range(n) if body[i]))
            else:
                send(out, 1, f"unknown op {op}".encode())
        except Exception as e:
            send(out, 1, f"{env_id}: {type(e).__name__}: {e}".encode())


if __name__ == "__main__":
    main()

//! Gymnasium MuJoCo environments through preflab's Python worker, checked against Gymnasium and
//! MuJoCo run directly by the test: the same seeds and actions give the same observations,
//! rewards and flags; the drawn robot's geoms sit where MuJoCo's forward kinematics puts them;
//! a worker killed mid-episode, a missing Python, a missing package and an unknown id are
//! named errors. Under `CI=true` a missing gymnasium or mujoco fails these tests.

mod common;

use preflab::envs::gym::{GymBatch, GymEnv};
use preflab::envs::{self, Env, Shape};
use serde_json::Value;
use std::process::Command;
use std::time::{Duration, Instant};

const NEEDS: [&str; 3] = ["gymnasium", "mujoco", "numpy"];

/// Gymnasium itself, in the test's own Python: `episodes` seeded resets, each followed by the
/// same seeded float32 actions until the episode ends or `steps` pass.
const REFERENCE: &str = r#"
import json, sys, warnings
warnings.simplefilter("ignore")
import numpy as np, gymnasium as gym
env_id, seeds, steps = sys.argv[1], [int(s) for s in sys.argv[2].split(",")], int(sys.argv[3])
env = gym.make(env_id)
out = []
for seed in seeds:
    rng = np.random.default_rng(seed + 1000)
    obs, _ = env.reset(seed=seed)
    case = {"seed": seed, "reset": obs.tolist(), "actions": [], "obs": [], "reward": [], "terminated": [], "truncated": []}
    for t in range(steps):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        o, r, te, tr, _ = env.step(a)
        case["actions"].append(a.astype(np.float64).tolist())
        case["obs"].append(o.tolist()); case["reward"].append(float(r))
        case["terminated"].append(bool(te)); case["truncated"].append(bool(tr))
        if te or tr:
            break
    out.append(case)
print(json.dumps(out))
"#;

/// MuJoCo directly: the geoms' world positions and z axes for the qpos rows on stdin.
const KINEMATICS: &str = r#"
import json, sys, warnings
warnings.simplefilter("ignore")
import numpy as np, gymnasium as gym, mujoco
m = gym.make(sys.argv[1]).unwrapped.model
d = mujoco.MjData(m)
rows = json.load(sys.stdin)
out = []
for q in rows:
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    out.append({"xpos": d.geom_xpos.tolist(), "zaxis": d.geom_xmat.reshape(-1, 3, 3)[:, :, 2].tolist()})
print(json.dumps({"types": m.geom_type.tolist(), "group": m.geom_group.tolist(), "size": m.geom_size.tolist(), "poses": out}))
"#;

fn python_json(code: &str, args: &[&str], stdin: Option<String>) -> Value {
    use std::io::Write;
    let mut child = Command::new(common::python())
        .arg("-c")
        .arg(code)
        .args(args)
        // MuJoCo writes MUJOCO_LOG.TXT into the current folder on a warning (HalfCheetah's).
        .current_dir(std::env::temp_dir())
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python starts");
    child.stdin.take().unwrap().write_all(stdin.unwrap_or_default().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "python failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Each episode of an `eval --mcap` folder replayed in Gymnasium's own `env_id`: its steps and
/// frames, the largest observation or reward difference, the shape kinds drawn, the capsule
/// counts per frame, and whether every image shape is a PNG.
fn replay_in_gymnasium(env_id: &str, dir: &str) -> Value {
    let script = format!(
        r#"
import base64, json, warnings
warnings.simplefilter("ignore")
import numpy as np, gymnasium as gym
from mcap.reader import make_reader
env = gym.make({env_id:?})
out = []
for ep in json.load(open({dir:?} + "/index.json"))["episodes"]:
    path = {dir:?} + "/" + ep["file"]
    with open(path, "rb") as f:
        steps = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/rollout/step"])]
    with open(path, "rb") as f:
        frames = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/rollout/frame"])]
    obs, _ = env.reset(seed=ep["seed"])
    err = 0.0
    for s in steps:
        err = max(err, float(np.max(np.abs(np.asarray(s["observation"]) - obs))))
        obs, r, te, tr, _ = env.step(np.asarray(s["action"], np.float32))
        err = max(err, abs(r - s["reward"]))
    shapes = [sh for fr in frames for sh in fr["frame"]["shapes"]]
    kinds = sorted({{sh["kind"] for sh in shapes}})
    capsules = sorted({{sum(1 for sh in fr["frame"]["shapes"] if sh["kind"] == "capsule") for fr in frames}})
    pngs = all(base64.b64decode(sh["png"].split(",", 1)[1])[:4] == b"\x89PNG" for sh in shapes if sh["kind"] == "image")
    out.append(dict(steps=len(steps), frames=len(frames), err=err, kinds=kinds, capsules=capsules, pngs=pngs))
print(json.dumps(out))
"#
    );
    python_json(&script, &[], None)
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> f64 {
    assert_eq!(a.len(), b.len());
    let e = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(e <= tol, "{a:?} vs {b:?}: {e}");
    e
}

#[test]
fn rollouts_through_the_worker_equal_gymnasiums_own() {
    if !common::python_has(&NEEDS, "rollouts_through_the_worker_equal_gymnasiums_own") {
        return;
    }
    for id in ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "Hopper-v5"] {
        let want = python_json(REFERENCE, &[id, "0,7,123,5,6,8,9,10,11,12", "300"], None);
        let mut env = envs::make(&format!("gym:{id}")).unwrap();
        assert_eq!(env.spec().name, format!("gym:{id}"));
        let (mut steps, mut worst, mut ended) = (0, 0f64, 0);
        for case in want.as_array().unwrap() {
            let obs = env.reset(case["seed"].as_u64().unwrap()).unwrap();
            worst = worst.max(close(&obs, &floats(&case["reset"]), 1e-12));
            for (t, a) in case["actions"].as_array().unwrap().iter().enumerate() {
                let s = env.step(&floats(a)).unwrap();
                worst = worst.max(close(&s.obs, &floats(&case["obs"][t]), 1e-12));
                worst = worst.max((s.reward - case["reward"][t].as_f64().unwrap()).abs());
                assert_eq!(s.terminated, case["terminated"][t].as_bool().unwrap(), "{id} step {t}");
                assert_eq!(s.truncated, case["truncated"][t].as_bool().unwrap(), "{id} step {t}");
                ended += usize::from(s.terminated);
                steps += 1;
            }
        }
        assert!(worst <= 1e-12, "{id}: {worst}");
        assert!(steps >= 200, "{id}: {steps} steps compared");
        if id.starts_with("Hopper") {
            assert!(ended > 0, "random hoppers fall: the terminal rule was compared");
        }
    }
}

#[test]
fn a_batch_steps_its_environments_independently() {
    if !common::python_has(&NEEDS, "a_batch_steps_its_environments_independently") {
        return;
    }
    let want = python_json(REFERENCE, &["Hopper-v4", "3,4,5", "60"], None);
    let cases = want.as_array().unwrap();
    let mut b = GymBatch::spawn("Hopper-v4", 3).unwrap();
    // Env 2 is reset alone first: the others keep their state until reset themselves.
    b.reset(&[None, None, Some(5)]).unwrap();
    let resets = b.reset(&[Some(3), Some(4), None]).unwrap();
    for (i, (obs, state)) in resets.iter().enumerate() {
        close(obs, &floats(&cases[i]["reset"]), 0.0);
        assert_eq!(state.len(), 12, "qpos and qvel of the hopper");
    }
    let len = |i: usize| cases[i]["actions"].as_array().unwrap().len();
    let mut t = [0usize; 3];
    // Env 1 waits every other step: a paused env neither moves nor answers.
    for k in 0..120 {
        let acts: Vec<Option<Vec<f64>>> = (0..3)
            .map(|i| (t[i] < len(i) && (i != 1 || k % 2 == 0)).then(|| floats(&cases[i]["actions"][t[i]])))
            .collect();
        let refs: Vec<Option<&[f64]>> = acts.iter().map(|a| a.as_deref()).collect();
        for (i, got) in b.step(&refs).unwrap().into_iter().enumerate() {
            match got {
                Some(s) => {
                    close(&s.step.obs, &floats(&cases[i]["obs"][t[i]]), 0.0);
                    t[i] += 1;
                }
                None => assert!(refs[i].is_none()),
            }
        }
    }
    assert!((0..3).all(|i| t[i] == len(i)), "{t:?}");
    // Bad input is named, and the worker survives it.
    let err = b.step(&[Some(&[0.0, 0.0][..]), None, None]).unwrap_err().to_string();
    assert!(err.contains("action 0") && err.contains("expected 3"), "{err}");
    assert!(b.reset(&[Some(1), Some(2), Some(3)]).is_ok());
}

#[test]
fn drawn_geoms_sit_where_mujoco_puts_them() {
    if !common::python_has(&NEEDS, "drawn_geoms_sit_where_mujoco_puts_them") {
        return;
    }
    for id in ["Hopper-v4", "Walker2d-v4", "HalfCheetah-v4"] {
        // States along a random rollout, drawn in one request.
        let mut env = GymEnv::spawn(id).unwrap();
        env.reset(11).unwrap();
        let mut states = Vec::new();
        for t in 0..80 {
            let a: Vec<f64> = (0..env.spec().action_space.dim())
                .map(|i| ((t * 7 + i * 3) % 11) as f64 / 5.5 - 1.0)
                .collect();
            states.push(env.state());
            if env.step(&a).unwrap().terminated {
                break;
            }
        }
        let frames = env.frames_of(&states).unwrap();
        let nq = env.info().nq;
        let qpos: Vec<Vec<f64>> = states.iter().map(|s| s[..nq].to_vec()).collect();
        let mj = python_json(KINEMATICS, &[id], Some(serde_json::to_string(&qpos).unwrap()));
        let types: Vec<u64> = mj["types"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let capsules: Vec<usize> = (0..types.len()).filter(|&g| types[g] == 3).collect();
        assert!(capsules.len() >= 4, "{id}: {types:?}");
        let mut worst = 0f64;
        for (k, f) in frames.iter().enumerate() {
            let drawn: Vec<([f64; 2], [f64; 2], f64)> = f
                .shapes
                .iter()
                .filter_map(|s| match s {
                    Shape::Capsule { from, to, radius, .. } => Some((*from, *to, *radius)),
                    _ => None,
                })
                .collect();
            assert_eq!(drawn.len(), capsules.len(), "{id} frame {k}: every capsule is drawn");
            for &g in &capsules {
                let p = floats(&mj["poses"][k]["xpos"][g]);
                let z = floats(&mj["poses"][k]["zaxis"][g]);
                let size = floats(&mj["size"][g]);
                let (r, hl) = (size[0], size[1]);
                // The side view: world (x, z). Match the capsule by its ends.
                let want_from = [p[0] - hl * z[0], p[2] - hl * z[2]];
                let want_to = [p[0] + hl * z[0], p[2] + hl * z[2]];
                let err = |d: &([f64; 2], [f64; 2], f64)| {
                    (d.0[0] - want_from[0])
                        .abs()
                        .max((d.0[1] - want_from[1]).abs())
                        .max((d.1[0] - want_to[0]).abs())
                        .max((d.1[1] - want_to[1]).abs())
                        .max((d.2 - r).abs())
                };
                let best = drawn.iter().map(err).fold(f64::INFINITY, f64::min);
                worst = worst.max(best);
            }
            // The camera follows the robot: its root is inside the view.
            let root = floats(&mj["poses"][k]["xpos"][1]);
            assert!(root[0] > f.view[0] && root[0] < f.view[2] && root[2] < f.view[3], "{id} frame {k}");
            assert!(f.view[2] - f.view[0] < 8.0, "{id}: framed on the robot: {:?}", f.view);
        }
        assert!(worst < 1e-9, "{id}: drawn capsules are {worst} from MuJoCo's");
    }
}

/// A robot that is not planar (Adroit's hand, through gymnasium-robotics) is drawn by a fixed
/// orbit camera (MuJoCo's azimuth 135°, elevation −25°): every visible box and cylinder is a
/// polygon centred on the projection of where MuJoCo puts it (a centrally symmetric hull: its
/// vertices' mean is the centre), every visible mesh is drawn, and the view stays put while the
/// hand moves.
#[test]
fn a_hand_is_drawn_from_a_fixed_camera_where_mujoco_puts_its_geoms() {
    if !common::python_has(&["gymnasium", "gymnasium_robotics", "mujoco", "numpy"], "a_hand_is_drawn") {
        return;
    }
    let id = "AdroitHandPen-v1";
    let mut env = GymEnv::spawn(id).unwrap();
    env.reset(3).unwrap();
    let mut states = vec![env.state()];
    for t in 0..10 {
        let a: Vec<f64> =
            (0..env.spec().action_space.dim()).map(|i| (((t + i) % 5) as f64 - 2.0) / 2.0).collect();
        env.step(&a).unwrap();
        states.push(env.state());
    }
    let frames = env.frames_of(&states).unwrap();
    let nq = env.info().nq;
    let qpos: Vec<Vec<f64>> = states.iter().map(|s| s[..nq].to_vec()).collect();
    // The pen's target orientation is set in the model at reset, not in qpos: MuJoCo's side
    // resets with the same seed.
    let code = KINEMATICS
        .replace("gymnasium as gym, mujoco", "gymnasium as gym, gymnasium_robotics, mujoco")
        .replace(
            "m = gym.make(sys.argv[1]).unwrapped.model",
            "e = gym.make(sys.argv[1]); e.reset(seed=3); m = e.unwrapped.model",
        );
    let mj = python_json(&code, &[id], Some(serde_json::to_string(&qpos).unwrap()));
    let ints =
        |k: &str| -> Vec<u64> { mj[k].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect() };
    let (types, groups) = (ints("types"), ints("group"));
    let visible = |g: usize| groups[g] <= 2;
    let solids: Vec<usize> =
        (0..types.len()).filter(|&g| visible(g) && (types[g] == 5 || types[g] == 6)).collect();
    let meshes = (0..types.len()).filter(|&g| visible(g) && types[g] == 7).count();
    assert!(solids.len() >= 10 && meshes >= 10, "{types:?} {groups:?}");
    let (a, e) = (135f64.to_radians(), (-25f64).to_radians());
    let forward = [e.cos() * a.cos(), e.cos() * a.sin(), -e.sin()];
    let right = [a.sin(), -a.cos(), 0.0];
    let up = [
        right[1] * forward[2] - right[2] * forward[1],
        right[2] * forward[0] - right[0] * forward[2],
        right[0] * forward[1] - right[1] * forward[0],
    ];
    let dot = |u: [f64; 3], v: &[f64]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
    for (k, f) in frames.iter().enumerate() {
        assert_eq!(f.view, frames[0].view, "frame {k}: the camera is fixed");
        let centres: Vec<[f64; 2]> = f
            .shapes
            .iter()
            .filter_map(|s| match s {
                Shape::Polygon { points, .. } => {
                    let n = points.len() as f64;
                    Some([
                        points.iter().map(|p| p[0]).sum::<f64>() / n,
                        points.iter().map(|p| p[1]).sum::<f64>() / n,
                    ])
                }
                _ => None,
            })
            .collect();
        assert!(centres.len() >= solids.len() + meshes, "frame {k}: {} polygons", centres.len());
        for &g in &solids {
            let p = floats(&mj["poses"][k]["xpos"][g]);
            let want = [dot(right, &p), dot(up, &p)];
            let d = centres
                .iter()
                .map(|c| (c[0] - want[0]).abs().max((c[1] - want[1]).abs()))
                .fold(f64::INFINITY, f64::min);
            let v = f.view;
            if want[0] < v[0] || want[0] > v[2] || want[1] < v[1] || want[1] > v[3] {
                continue; // Outside the view: culled.
            }
            assert!(
                d < 1e-9,
                "frame {k}: geom {g} (type {}) is drawn {d} from where MuJoCo puts it",
                types[g]
            );
        }
    }
    assert_ne!(frames[0].shapes, frames[10].shapes, "the hand moved");
}

#[test]
fn a_killed_worker_is_a_named_error_not_a_hang() {
    if !common::python_has(&NEEDS, "a_killed_worker_is_a_named_error_not_a_hang") {
        return;
    }
    let mut env = GymEnv::spawn("Hopper-v4").unwrap();
    env.reset(0).unwrap();
    for _ in 0..5 {
        env.step(&[0.1, -0.2, 0.3]).unwrap();
    }
    let pid = env.pid().to_string();
    assert!(Command::new("kill").args(["-9", &pid]).status().unwrap().success());
    let t0 = Instant::now();
    let err = env.step(&[0.1, -0.2, 0.3]).unwrap_err().to_string();
    assert!(t0.elapsed() < Duration::from_secs(10), "answered in {:?}", t0.elapsed());
    assert!(err.contains("gym:Hopper-v4") && err.contains("died") && err.contains("SIGKILL"), "{err}");
    // Later calls give the same reason at once.
    let again = env.reset(1).unwrap_err().to_string();
    assert!(again.contains("died"), "{again}");
}

/// A worker that stops answering (here SIGSTOP: alive, silent) is killed after the reply
/// limit and named, rather than blocking its caller for ever: waiting for its reply, or
/// sending it a request its pipe cannot hold.
#[test]
fn a_hung_worker_is_killed_after_the_reply_limit() {
    if !common::python_has(&NEEDS, "a_hung_worker_is_killed_after_the_reply_limit") {
        return;
    }
    let mut env = GymEnv::spawn("Hopper-v4").unwrap();
    env.reset(0).unwrap();
    env.set_reply_timeout(Some(Duration::from_millis(1500)));
    let pid = env.pid().to_string();
    assert!(Command::new("kill").args(["-STOP", &pid]).status().unwrap().success());
    let t0 = Instant::now();
    let err = env.step(&[0.1, -0.2, 0.3]).unwrap_err().to_string();
    let took = t0.elapsed();
    assert!(took >= Duration::from_millis(1400) && took < Duration::from_secs(10), "answered in {took:?}");
    assert!(
        err.contains("did not answer within 1.5 s and was killed") && err.contains("PREFLAB_WORKER_TIMEOUT"),
        "{err}"
    );
    assert!(env.is_dead());
    let again = env.reset(1).unwrap_err().to_string();
    assert!(again.contains("did not answer"), "{again}");
    // It is gone, not left stopped.
    std::thread::sleep(Duration::from_millis(300));
    let alive = Command::new("kill").args(["-0", &pid]).output().unwrap().status.success();
    let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| s.contains(") Z "));
    assert!(!alive || zombie, "worker {pid} still runs");

    // A request larger than the pipe holds, sent to a stopped worker: the write gives up too.
    let mut env = GymEnv::spawn("Hopper-v4").unwrap();
    env.reset(0).unwrap();
    env.set_reply_timeout(Some(Duration::from_millis(1500)));
    assert!(Command::new("kill").args(["-STOP", &env.pid().to_string()]).status().unwrap().success());
    let states = vec![env.state(); 5000];
    let t0 = Instant::now();
    let err = env.frames_of(&states).unwrap_err().to_string();
    assert!(t0.elapsed() < Duration::from_secs(10), "answered in {:?}", t0.elapsed());
    assert!(err.contains("did not answer within 1.5 s"), "{err}");
}

#[test]
fn the_drawing_pool_replaces_a_dead_worker() {
    if !common::python_has(&NEEDS, "the_drawing_pool_replaces_a_dead_worker") {
        return;
    }
    let pool = preflab::envs::gym::DrawPool::new();
    let mut env = GymEnv::spawn("Hopper-v4").unwrap();
    env.reset(2).unwrap();
    let states = vec![env.state(); 3];
    assert_eq!(pool.frames("gym:Hopper-v4", &states).unwrap().len(), 3);
    let first = pool.worker_pid("gym:Hopper-v4").unwrap();
    assert!(Command::new("kill").args(["-9", &first.to_string()]).status().unwrap().success());
    // The request that finds it dead is answered by a fresh worker.
    assert_eq!(pool.frames("gym:Hopper-v4", &states).unwrap().len(), 3);
    assert_ne!(pool.worker_pid("gym:Hopper-v4"), Some(first));
}

#[test]
fn a_worker_exits_with_its_owner() {
    if !common::python_has(&NEEDS, "a_worker_exits_with_its_owner") {
        return;
    }
    let env = GymEnv::spawn("Hopper-v4").unwrap();
    let pid = env.pid();
    drop(env);
    let alive = || std::path::Path::new(&format!("/proc/{pid}")).exists();
    let t0 = Instant::now();
    while alive() && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(!alive(), "worker {pid} outlived its handle");
}

#[test]
fn missing_python_packages_and_ids_are_named() {
    let err = GymEnv::spawn_with("/nonexistent/python3", "Hopper-v4").unwrap_err().to_string();
    assert!(err.contains("cannot start Python") && err.contains("PREFLAB_PYTHON"), "{err}");
    if !common::python_has(&NEEDS, "missing_python_packages_and_ids_are_named") {
        return;
    }
    // An interpreter without site-packages lacks numpy, gymnasium and mujoco.
    let dir = std::env::temp_dir().join(format!("preflab-gym-nosite-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wrapper = dir.join("python-nosite");
    std::fs::write(&wrapper, format!("#!/bin/sh\nexec {} -S \"$@\"\n", common::python())).unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&wrapper, std::fs::Permissions::from_mode(0o755)).unwrap();
    let err = GymEnv::spawn_with(wrapper.to_str().unwrap(), "Hopper-v4").unwrap_err().to_string();
    assert!(err.contains("missing Python package 'numpy'") && err.contains("pip install numpy"), "{err}");
    let err = GymEnv::spawn("NoSuchRobot-v9").unwrap_err().to_string();
    assert!(err.contains("unknown Gymnasium environment id 'NoSuchRobot-v9'"), "{err}");
    let err = GymEnv::spawn("Hopper-v4; rm -rf /").unwrap_err().to_string();
    assert!(err.contains("letters, digits"), "{err}");
    let err = GymEnv::spawn("CartPole-v1").unwrap_err().to_string();
    assert!(err.contains("has a Discrete action space") && err.contains("Pendulum-v1"), "{err}");
    std::fs::remove_dir_all(dir).ok();
}

/// Hopper's behaviour data has D4RL's quality ladder: the ARS linear policy (the expert, at
/// its 0.1 noise) well above the noisy `medium`, itself in D4RL's medium band, far above random.
#[test]
fn hopper_behaviour_data_has_the_intended_quality() {
    if !common::python_has(&NEEDS, "hopper_behaviour_data_has_the_intended_quality") {
        return;
    }
    use preflab::data::generate::{Skill, episode_returns};
    let r = preflab::data::score::reference("gym:Hopper-v4").unwrap();
    let score = |skill: Skill| {
        let returns = episode_returns("gym:Hopper-v4", skill, 10, 0).unwrap();
        r.normalize(returns.iter().sum::<f64>() / returns.len() as f64)
    };
    let (random, medium, expert) =
        (score(Skill::RANDOM), score(Skill::medium("gym:Hopper-v4")), score(Skill::EXPERT));
    assert!(random < 5.0, "random {random:.1}");
    assert!((25.0..=55.0).contains(&medium), "medium {medium:.1}");
    assert!(expert > 70.0, "expert {expert:.1}");
}

/// The CLI on a Gymnasium task: generate a dataset, train on it, evaluate into MCAP; the
/// rollout's actions replayed in Gymnasium from the logged seed give the logged observations,
/// and every frame draws the hopper's four capsules.
#[test]
fn generate_train_and_evaluate_on_gym_hopper_through_the_cli() {
    if !common::python_has(
        &["gymnasium", "mujoco", "numpy", "mcap", "h5py"],
        "generate_train_and_evaluate_on_gym_hopper_through_the_cli",
    ) {
        return;
    }
    let dir = std::env::temp_dir().join(format!("preflab-gym-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let p = |name: &str| dir.join(name).to_str().unwrap().to_string();
    let run = common::preflab_ok;
    run(&[
        "dataset",
        "generate",
        "--env",
        "gym:Hopper-v4",
        "--policy",
        "random",
        "--steps",
        "1500",
        "--seed",
        "2",
        "--out",
        &p("hop.hdf5"),
    ]);
    let shapes = python_json(
        "import h5py, json, sys; f = h5py.File(sys.argv[1]); print(json.dumps({k: list(f[k].shape) for k in ['observations', 'actions', 'infos/qpos', 'infos/qvel']} | {'env': f.attrs['env'] if 'env' in f.attrs else None}))",
        &[&p("hop.hdf5")],
        None,
    );
    assert_eq!(shapes["observations"], serde_json::json!([1500, 11]), "{shapes}");
    assert_eq!(shapes["infos/qpos"], serde_json::json!([1500, 6]), "{shapes}");
    assert_eq!(shapes["infos/qvel"], serde_json::json!([1500, 6]), "{shapes}");
    // An environment without a controller takes only random actions, and says so.
    let bad = Command::new(env!("CARGO_BIN_EXE_preflab"))
        .args([
            "dataset",
            "generate",
            "--env",
            "gym:Walker2d-v4",
            "--policy",
            "expert",
            "--steps",
            "10",
            "--out",
            &p("x.hdf5"),
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("only --policy random"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );

    run(&[
        "train",
        "--algo",
        "td3bc",
        "--dataset",
        &p("hop.hdf5"),
        "--env",
        "gym:Hopper-v4",
        "--steps",
        "100",
        "--eval-every",
        "100",
        "--eval-episodes",
        "1",
        "--set",
        "hidden=32",
        "--out",
        &p("run"),
    ]);
    let report: Value = serde_json::from_str(&run(&[
        "eval",
        "--policy",
        &p("run"),
        "--env",
        "gym:Hopper-v4",
        "--episodes",
        "2",
        "--seed",
        "40",
        "--mcap",
        &p("mcap"),
        "--json",
    ]))
    .unwrap();
    assert!(report["normalized_score_mean"].is_number(), "D4RL's hopper reference applies: {report}");
    let got = replay_in_gymnasium("Hopper-v4", &p("mcap"));
    for ep in got.as_array().unwrap() {
        assert!(ep["steps"].as_u64().unwrap() > 5, "{got}");
        assert_eq!(ep["frames"].as_u64().unwrap(), ep["steps"].as_u64().unwrap() + 1, "{got}");
        assert!(ep["err"].as_f64().unwrap() < 1e-6, "the rollout is Gymnasium's (float32 logs): {got}");
        assert_eq!(ep["capsules"], serde_json::json!([4]), "{got}");
    }
    std::fs::remove_dir_all(dir).ok();
}

/// Issue 25: `gym:Pendulum-v1` was refused ("not a MuJoCo environment"). An environment that is
/// not a MuJoCo one steps as Gymnasium steps it, its state is its `state` array (settable, so
/// stored rows can be drawn), and its frames are its own renderer's pictures: one PNG per
/// frame, the size the worker described, different for different states and the same for the
/// same state; through the CLI it generates a dataset, trains and evaluates, and its MCAP
/// rollout replays in Gymnasium with a picture per step.
#[test]
fn an_environment_that_is_not_a_mujoco_one_steps_renders_and_evaluates_through_the_worker() {
    if !common::python_has(
        &["gymnasium", "numpy", "pygame", "mcap", "h5py"],
        "an_environment_that_is_not_a_mujoco_one_steps_renders_and_evaluates_through_the_worker",
    ) {
        return;
    }
    let want = python_json(REFERENCE, &["Pendulum-v1", "0,7", "60"], None);
    let mut env = GymEnv::spawn("Pendulum-v1").unwrap();
    assert!(env.info().mujoco.is_none() && env.info().nq == 2 && env.info().nv == 0, "{:?}", env.info());
    assert_eq!(env.spec().state_names, ["state0", "state1"]);
    let mut worst = 0f64;
    for case in want.as_array().unwrap() {
        let obs = env.reset(case["seed"].as_u64().unwrap()).unwrap();
        worst = worst.max(close(&obs, &floats(&case["reset"]), 1e-12));
        for (t, a) in case["actions"].as_array().unwrap().iter().enumerate() {
            let s = env.step(&floats(a)).unwrap();
            worst = worst.max(close(&s.obs, &floats(&case["obs"][t]), 1e-12));
            worst = worst.max((s.reward - case["reward"][t].as_f64().unwrap()).abs());
        }
    }
    assert!(worst <= 1e-12, "Pendulum-v1 through the worker: {worst}");
    // The state array is settable: the observation of angle 3, speed 1 is (cos 3, sin 3, 1).
    let obs = env.reset_to(&[3.0, 1.0]).unwrap();
    assert!(close(&obs, &[3f64.cos(), 3f64.sin(), 1.0], 1e-6) < 1e-6, "{obs:?}");
    let [h, w] = env.info().render.expect("Pendulum renders rgb_array pictures");
    assert!((50..=160).contains(&h) && (50..=160).contains(&w), "{h}x{w}");
    let frames = env.frames_of(&[vec![0.0, 0.0], vec![2.0, 0.0], vec![0.0, 0.0]]).unwrap();
    let png = |f: &preflab::envs::Frame| match &f.shapes[..] {
        [Shape::Image { at, size, png }] => {
            assert_eq!(
                (*at, *size, f.view),
                ([0.0, 0.0], [w as f64, h as f64], [0.0, 0.0, w as f64, h as f64])
            );
            png.clone()
        }
        other => panic!("one picture per frame, not {other:?}"),
    };
    let (up, side, again) = (png(&frames[0]), png(&frames[1]), png(&frames[2]));
    assert_ne!(up, side, "another angle, another picture");
    assert_eq!(up, again, "the same state, the same picture");
    let decoded = python_json(
        "import base64, json, struct, sys\nd = base64.b64decode(sys.stdin.read().split(',', 1)[1])\nprint(json.dumps([d[:8] == b'\\x89PNG\\r\\n\\x1a\\n', *struct.unpack('>II', d[16:24])]))",
        &[],
        Some(up),
    );
    assert_eq!(decoded, serde_json::json!([true, w, h]), "a PNG of the described size");
    let live = env.frame().unwrap();
    assert!(matches!(&live.shapes[..], [Shape::Image { .. }]), "{live:?}");
    assert!(
        env.frames_of(&[vec![0.0]]).unwrap_err().to_string().contains("2"),
        "a state of the wrong size is named"
    );

    let dir = std::env::temp_dir().join(format!("preflab-gym-render-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let p = |name: &str| dir.join(name).to_str().unwrap().to_string();
    let run = common::preflab_ok;
    run(&[
        "dataset",
        "generate",
        "--env",
        "gym:Pendulum-v1",
        "--policy",
        "random",
        "--steps",
        "600",
        "--seed",
        "2",
        "--out",
        &p("pend.hdf5"),
    ]);
    let shapes = python_json(
        "import h5py, json, sys; f = h5py.File(sys.argv[1]); print(json.dumps({k: list(f[k].shape) for k in ['observations', 'actions', 'infos/qpos', 'infos/qvel'] if k in f}))",
        &[&p("pend.hdf5")],
        None,
    );
    assert_eq!(shapes["observations"], serde_json::json!([600, 3]), "{shapes}");
    assert_eq!(
        shapes["infos/qpos"],
        serde_json::json!([600, 2]),
        "the state array, stored to draw rows: {shapes}"
    );
    // The annotator page's drawing of a stored segment: the renderer's pictures of its rows.
    let ds = preflab::data::d4rl::read(std::path::Path::new(&p("pend.hdf5"))).unwrap();
    let pool = preflab::envs::gym::DrawPool::new();
    let seg = preflab::app::frames::segment_view(&pool, "gym:Pendulum-v1", &ds, 10, 5).unwrap();
    assert_eq!(seg.frames.len(), 5);
    assert!(seg.frames.iter().all(|f| matches!(&f[..], [Shape::Image { .. }])), "{:?}", seg.frames[0]);
    run(&[
        "train",
        "--algo",
        "td3bc",
        "--dataset",
        &p("pend.hdf5"),
        "--env",
        "gym:Pendulum-v1",
        "--steps",
        "50",
        "--eval-every",
        "50",
        "--eval-episodes",
        "1",
        "--set",
        "hidden=32",
        "--out",
        &p("run"),
    ]);
    run(&[
        "eval",
        "--policy",
        &p("run"),
        "--env",
        "gym:Pendulum-v1",
        "--episodes",
        "2",
        "--seed",
        "40",
        "--mcap",
        &p("mcap"),
        "--json",
    ]);
    let got = replay_in_gymnasium("Pendulum-v1", &p("mcap"));
    for ep in got.as_array().unwrap() {
        assert_eq!(ep["steps"], 200, "Pendulum-v1's time limit: {got}");
        assert_eq!(ep["frames"].as_u64().unwrap(), 201, "a picture after the reset and each step: {got}");
        assert!(ep["err"].as_f64().unwrap() < 1e-6, "the rollout is Gymnasium's (float32 logs): {got}");
        assert_eq!(ep["kinds"], serde_json::json!(["image"]), "{got}");
        assert_eq!(ep["pngs"], true, "{got}");
    }
    std::fs::remove_dir_all(dir).ok();
}

/// Issue 37: the worker once ran `python -c` in the temp folder, so a `ctypes.py` planted
/// there ran as the server's user on every worker start. Modules named like the ones the
/// worker imports (`ctypes`, `json`, `numpy`, `gymnasium`) are planted in the temp folder, the
/// current folder and a `PYTHONPATH` folder of a `preflab env step` that starts a Hopper
/// worker; none may be imported, and the worker must still work.
#[test]
fn a_module_planted_in_the_temp_or_current_folder_is_never_imported() {
    if !common::python_has(&NEEDS, "a_module_planted_in_the_temp_or_current_folder_is_never_imported") {
        return;
    }
    let root = tempfile::tempdir().unwrap();
    let marks = root.path().join("marks");
    std::fs::create_dir_all(&marks).unwrap();
    let (tmp, cwd, path) = (root.path().join("tmp"), root.path().join("cwd"), root.path().join("pypath"));
    for dir in [&tmp, &cwd, &path] {
        std::fs::create_dir_all(dir).unwrap();
        for module in ["ctypes", "json", "numpy", "gymnasium", "sitecustomize", "usercustomize"] {
            let mark = marks.join(format!("{module}-{}", dir.file_name().unwrap().to_string_lossy()));
            std::fs::write(
                dir.join(format!("{module}.py")),
                format!("open({:?}, 'w').close()\n", mark.display()),
            )
            .unwrap();
        }
    }
    std::fs::write(root.path().join("actions.json"), "[[0.1, -0.2, 0.3]]").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_preflab"))
        .args(["env", "rollout", "--env", "gym:Hopper-v4", "--seed", "0", "--actions"])
        .arg(root.path().join("actions.json"))
        .current_dir(&cwd)
        .env("TMPDIR", &tmp)
        .env("PYTHONPATH", &path)
        .env("PYTHONSTARTUP", path.join("ctypes.py"))
        .output()
        .unwrap();
    let planted: Vec<String> = std::fs::read_dir(&marks)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(planted.is_empty(), "the worker imported planted modules: {planted:?}");
    assert!(out.status.success(), "the isolated worker failed: {}", String::from_utf8_lossy(&out.stderr));
    let first: Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(first["obs"].as_array().map(Vec::len), Some(11), "{first}");
    // The worker's own folder is gone once it exits.
    let left: Vec<_> = std::fs::read_dir(&tmp).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.iter().all(|n| !n.to_string_lossy().starts_with("preflab-gym-")), "left behind: {left:?}");
}

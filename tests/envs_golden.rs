//! The built-in environments replay the committed golden traces (recorded from Gymnasium and
//! MuJoCo by `scripts/golden_traces.py --seed 0`). The issue asks for 1e-5; the ports do far
//! better, and a loose bound would hide float32-emulation slips (one f32 ulp near 1 is 6e-8),
//! so the bound is 1e-12: the float32 observations must match exactly.

mod common;

const TOL: f64 = 1e-12;

fn check(name: &str, min_steps: usize) -> common::Replay {
    let path = common::fixtures().join("traces").join(format!("{name}.json"));
    let r = common::replay(&path, TOL);
    eprintln!("{name}: {} steps compared, max error {:.3e}", r.steps_compared, r.max_err);
    assert!(r.steps_compared >= min_steps, "{name}: only {} steps compared", r.steps_compared);
    r
}

#[test]
fn pendulum_matches_gymnasium() {
    check("pendulum", 1800);
}

#[test]
fn mountain_car_matches_gymnasium() {
    let r = check("mountain-car", 2000);
    assert!(r.terminations >= 3, "the pumping cases reach the flag ({} did)", r.terminations);
}

#[test]
fn point_maze_matches_mujoco_in_free_space() {
    for name in ["point-maze-umaze", "point-maze-medium-dense", "point-maze-large"] {
        check(name, 30);
    }
}

/// At walls the port uses its own contact rule, so it is not exact there; this bounds how far
/// one step from a MuJoCo state near a wall lands from MuJoCo's next position (measured: about
/// 0.025; MuJoCo keeps the normal velocity and sinks a few mm where preflab stops at the face).
/// Every MuJoCo state must also be accepted by `reset_to` (sunk balls are settled on the face).
#[test]
fn point_maze_stays_close_to_mujoco_at_walls() {
    let mut compared = 0;
    let mut max_err: f64 = 0.0;
    for name in ["point-maze-umaze", "point-maze-medium-dense", "point-maze-large"] {
        let path = common::fixtures().join("traces").join(format!("{name}.json"));
        let trace: common::Trace = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let mut env = preflab::envs::make(name).unwrap();
        for case in &trace.cases {
            for t in 0..case.steps.len() - 1 {
                let here = &case.steps[t];
                env.reset_to(&here.obs).unwrap_or_else(|e| panic!("{name}: MuJoCo state refused: {e}"));
                if here.free_space {
                    continue;
                }
                let got = env.step(&case.actions[t + 1]).unwrap();
                let want = &case.steps[t + 1].obs;
                let err = (got.obs[0] - want[0]).abs().max((got.obs[1] - want[1]).abs());
                max_err = max_err.max(err);
                compared += 1;
            }
        }
    }
    eprintln!("{compared} near-wall steps, max position error {max_err:.4}");
    assert!(compared >= 100, "only {compared} near-wall steps");
    assert!(max_err < 0.04, "near-wall position error {max_err}");
}

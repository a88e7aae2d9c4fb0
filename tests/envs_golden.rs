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

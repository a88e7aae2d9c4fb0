//! The built-in environments replay the committed golden traces (recorded from Gymnasium and
//! MuJoCo by `scripts/golden_traces.py --seed 0`) to 1e-5.

mod common;

const TOL: f64 = 1e-5;

fn check(name: &str, min_steps: usize) {
    let path = common::fixtures().join("traces").join(format!("{name}.json"));
    let r = common::replay(&path, TOL);
    eprintln!("{name}: {} steps compared, max error {:.3e}", r.steps_compared, r.max_err);
    assert!(r.steps_compared >= min_steps, "{name}: only {} steps compared", r.steps_compared);
}

#[test]
fn pendulum_matches_gymnasium() {
    check("pendulum", 1800);
}

#[test]
fn mountain_car_matches_gymnasium() {
    check("mountain-car", 2000);
}

#[test]
fn point_maze_matches_mujoco_in_free_space() {
    for name in ["point-maze-umaze", "point-maze-medium-dense", "point-maze-large"] {
        check(name, 30);
    }
}

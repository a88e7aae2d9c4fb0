//! What the annotator page draws: each segment's frames, computed from the dataset's recorded
//! states (`infos/qpos` and `infos/qvel`) by the environment's own drawing: a built-in one's,
//! or a Gymnasium robot's geoms from one forward-kinematics call of a pooled worker. Shapes
//! that every frame of the segment shares (maze walls, the hill) are sent once as the
//! background, so a frame carries only what moves; a camera that follows the robot gives
//! each frame its own view.

use super::{AppError, AppResult};
use crate::data::Dataset;
use crate::envs::{self, Shape, gym::DrawPool};
use serde::Serialize;

/// One segment, ready to draw.
#[derive(Debug, Clone, Serialize)]
pub struct SegmentView {
    /// `[x_min, y_min, x_max, y_max]`, world units (y up).
    pub view: [f64; 4],
    /// Shapes common to every frame, drawn first.
    pub background: Vec<Shape>,
    /// Per step, the shapes drawn on top of the background.
    pub frames: Vec<Vec<Shape>>,
    /// Per step, the view, when the camera moves (a robot followed along the floor).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub views: Option<Vec<[f64; 4]>>,
}

/// The frames of rows `[start, start + len)` of `ds`, drawn by environment `env` (Gymnasium
/// ones by `pool`'s worker).
pub fn segment_view(
    pool: &DrawPool,
    env: &str,
    ds: &Dataset,
    start: usize,
    len: usize,
) -> AppResult<SegmentView> {
    // An environment drawn by its renderer stores its whole state as `infos/qpos` (no qvel);
    // a state of the wrong length for `env` is named by the drawing below.
    let Some(qpos) = &ds.qpos else {
        return Err(AppError::Invalid(
            "this dataset has no infos/qpos and infos/qvel, so its segments cannot be drawn".into(),
        ));
    };
    if len == 0 || start + len > ds.len() {
        return Err(AppError::Invalid(format!("rows {start}..{} are outside the dataset", start + len)));
    }
    let states: Vec<Vec<f64>> = (start..start + len)
        .map(|row| {
            let qvel = ds.qvel.as_ref().map(|q| q.row(row)).unwrap_or_default();
            qpos.row(row).iter().chain(qvel).map(|&v| f64::from(v)).collect()
        })
        .collect();
    let drawn = if env.starts_with(envs::gym::PREFIX) {
        pool.frames(env, &states)
    } else {
        envs::make(env).and_then(|mut e| e.frames_of(&states))
    };
    let drawn = drawn.map_err(|e| AppError::Invalid(format!("rows {start}..{}: {e}", start + len)))?;
    let view = drawn[0].view;
    let moving = drawn.iter().any(|f| f.view != view);
    let views = moving.then(|| drawn.iter().map(|f| f.view).collect());
    let all: Vec<Vec<Shape>> = drawn.into_iter().map(|f| f.shapes).collect();
    // The longest prefix of shapes equal in every frame.
    let first = all[0].clone();
    let common =
        all.iter().fold(first.len(), |n, f| first.iter().zip(f).take(n).take_while(|(a, b)| a == b).count());
    let background = first[..common].to_vec();
    let frames = all.into_iter().map(|f| f[common..].to_vec()).collect();
    Ok(SegmentView { view, background, frames, views })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::generate::{GenerateConfig, PolicyKind, generate};

    #[test]
    fn maze_walls_go_to_the_background_and_the_ball_moves() {
        let cfg = GenerateConfig {
            env: "point-maze-umaze".into(),
            policy: PolicyKind::Medium,
            steps: 300,
            seed: 3,
        };
        let ds = generate(&cfg, &mut |_| {}).unwrap();
        let pool = DrawPool::new();
        let v = segment_view(&pool, "point-maze-umaze", &ds, 10, 40).unwrap();
        assert!(v.views.is_none(), "the maze does not move");
        assert_eq!(v.frames.len(), 40);
        assert!(v.background.len() > 4, "walls are shared: {}", v.background.len());
        assert!(v.frames.iter().all(|f| !f.is_empty() && f.len() < 4));
        assert_ne!(v.frames[0], v.frames[39], "the ball moved");
        assert!(segment_view(&pool, "point-maze-umaze", &ds, 290, 40).is_err());
    }
}

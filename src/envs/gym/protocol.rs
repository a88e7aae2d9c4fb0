//! What the worker says: the environment's info (spaces, limits, geoms) and a batch step's
//! results, as read from its binary frames.

use super::*;
use crate::envs::{BoxSpace, EnvSpec, Step};
use serde::Deserialize;

/// A box space as the worker sends it: `null` for an infinite bound.
#[derive(Debug, Clone, Deserialize)]
pub(super) struct RawBox {
    low: Vec<Option<f64>>,
    high: Vec<Option<f64>>,
}

impl RawBox {
    pub(super) fn to_box(&self) -> BoxSpace {
        BoxSpace {
            low: self.low.iter().map(|v| v.unwrap_or(f64::NEG_INFINITY)).collect(),
            high: self.high.iter().map(|v| v.unwrap_or(f64::INFINITY)).collect(),
        }
    }
}

/// One MuJoCo geom of the model, as the worker describes it.
#[derive(Debug, Clone, Deserialize)]
pub struct GeomInfo {
    /// `mjtGeom`: 0 plane, 2 sphere, 3 capsule, 4 ellipsoid, 5 cylinder, 6 box, 7 mesh.
    #[serde(rename = "type")]
    pub kind: u8,
    /// `geom_size` (meaning depends on the type).
    pub size: [f64; 3],
    /// Colour: the geom's own, or an untextured material's where the geom keeps the default.
    pub rgba: [f64; 4],
    /// Visibility group (MuJoCo shows 0-2 by default).
    pub group: i32,
    /// The body it belongs to.
    pub body: usize,
    /// Bounding box in the geom's frame: centre (3), half sizes (3).
    pub aabb: [f64; 6],
}

/// What a worker says of its environment when it starts.
#[derive(Debug, Clone, Deserialize)]
pub struct GymInfo {
    /// The Gymnasium id (without `gym:`).
    pub id: String,
    /// Environments in the worker.
    pub batch: usize,
    /// Gymnasium's version.
    pub gymnasium: String,
    /// MuJoCo's version; `None` for an environment that is not a MuJoCo one (its state is
    /// the unwrapped env's `state` array, `nq` values, and its renderer draws it).
    pub mujoco: Option<String>,
    observation_space: RawBox,
    action_space: RawBox,
    /// The TimeLimit of the registration.
    pub max_episode_steps: usize,
    /// Seconds per step.
    pub dt: f64,
    /// MuJoCo's `nq`.
    pub nq: usize,
    /// MuJoCo's `nv`.
    pub nv: usize,
    /// Joint names, in model order.
    pub joints: Vec<String>,
    /// The model's reference pose.
    pub qpos0: Vec<f64>,
    /// Every geom of the model.
    pub geoms: Vec<GeomInfo>,
    /// `[height, width]` of the renderer's pictures (environments that are not MuJoCo ones
    /// and can render), pixels.
    #[serde(default)]
    pub render: Option<[usize; 2]>,
}

/// The largest picture side the worker sends (it block-averages down to 160).
pub const MAX_PICTURE_SIDE: usize = 1024;

impl GymInfo {
    /// The environment's description in preflab's terms.
    pub fn spec(&self) -> EnvSpec {
        let (names, engine): (Vec<String>, String) = match &self.mujoco {
            Some(v) => (
                (0..self.nq)
                    .map(|i| format!("qpos{i}"))
                    .chain((0..self.nv).map(|i| format!("qvel{i}")))
                    .collect(),
                format!("MuJoCo {v}"),
            ),
            None => ((0..self.nq).map(|i| format!("state{i}")).collect(), "drawn by its own renderer".into()),
        };
        EnvSpec {
            name: format!("{PREFIX}{}", self.id),
            reference: format!("Gymnasium {} (gymnasium {}, {engine})", self.id, self.gymnasium),
            observation_space: self.observation_space.to_box(),
            action_space: self.action_space.to_box(),
            max_episode_steps: self.max_episode_steps,
            state_names: names,
        }
    }

    pub(super) fn check(&self) -> std::result::Result<(), String> {
        let (o, a) = (&self.observation_space, &self.action_space);
        if o.low.len() != o.high.len() || a.low.len() != a.high.len() || a.low.is_empty() {
            return Err("the worker described malformed spaces".into());
        }
        if self.qpos0.len() != self.nq || self.batch == 0 {
            return Err("the worker described a malformed model".into());
        }
        if self.mujoco.is_none() && (self.nv != 0 || !self.geoms.is_empty()) {
            return Err("the worker described a model with geoms but no MuJoCo".into());
        }
        if self.render.is_some_and(|[h, w]| h == 0 || w == 0 || h > MAX_PICTURE_SIDE || w > MAX_PICTURE_SIDE)
        {
            return Err(format!("the worker described pictures of {:?} pixels", self.render));
        }
        Ok(())
    }

    /// Whether the environment is drawn by its own renderer (it is not a MuJoCo one).
    pub fn rendered(&self) -> bool {
        self.mujoco.is_none()
    }
}

/// The result of stepping one environment of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStep {
    /// The step itself.
    pub step: Step,
    /// MuJoCo state `qpos ++ qvel` after the step.
    pub state: Vec<f64>,
}

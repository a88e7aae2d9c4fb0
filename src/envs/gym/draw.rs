//! MuJoCo robots as preflab [`Frame`]s: the geoms' world poses (from the worker's forward
//! kinematics) projected orthographically onto the screen, each geom a capsule, circle or
//! polygon, far ones first.
//!
//! The planar robots (a model whose joints include the slides `rootx` and `rootz`: hopper,
//! walker2d, halfcheetah) are seen from the side, the camera following the root along x over
//! a floor with a tick every `tick` metres, so forward motion shows as the ticks sliding back.
//! Other models get a fixed camera (azimuth 135°, elevation 25°) framing the reference pose.
//!
//! Orthographic projection keeps MuJoCo's shapes exact where it can: a sphere is a disc and a
//! capsule a capsule of the same radius; boxes, cylinders, ellipsoids and meshes (their
//! bounding boxes) become the convex hulls of their projected outlines.

use super::{GeomInfo, GymBatch, GymEnv, PREFIX};
use crate::envs::{Color, Env, Frame, Result, Shape};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// `mjtGeom` values.
const PLANE: u8 = 0;
const SPHERE: u8 = 2;
const CAPSULE: u8 = 3;
const ELLIPSOID: u8 = 4;
const CYLINDER: u8 = 5;
const BOX: u8 = 6;

/// An orthographic camera: screen axes `right`, `up` and the viewing direction `forward`.
#[derive(Debug, Clone, Copy)]
struct Camera {
    right: [f64; 3],
    up: [f64; 3],
    forward: [f64; 3],
}

impl Camera {
    /// Looking along +y: screen x is world x, screen y is world z.
    const SIDE: Camera = Camera { right: [1.0, 0.0, 0.0], up: [0.0, 0.0, 1.0], forward: [0.0, 1.0, 0.0] };

    /// MuJoCo's free camera convention: azimuth and elevation in degrees.
    fn orbit(azimuth: f64, elevation: f64) -> Camera {
        let (a, e) = (azimuth.to_radians(), elevation.to_radians());
        let forward = [e.cos() * a.cos(), e.cos() * a.sin(), -e.sin()];
        let right = [a.sin(), -a.cos(), 0.0];
        let up = cross(right, forward);
        Camera { right, up, forward }
    }

    fn project(&self, p: [f64; 3]) -> [f64; 2] {
        [dot(self.right, p), dot(self.up, p)]
    }

    fn depth(&self, p: [f64; 3]) -> f64 {
        dot(self.forward, p)
    }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// One geom's pose: position and row-major rotation (columns are the geom's axes in world).
#[derive(Debug, Clone, Copy)]
struct Pose<'a> {
    pos: [f64; 3],
    mat: &'a [f64],
}

impl Pose<'_> {
    /// The world point at `local` in the geom's frame.
    fn at(&self, local: [f64; 3]) -> [f64; 3] {
        let m = self.mat;
        let mut p = self.pos;
        for (r, pr) in p.iter_mut().enumerate() {
            *pr += m[3 * r] * local[0] + m[3 * r + 1] * local[1] + m[3 * r + 2] * local[2];
        }
        p
    }
}

/// How a model is drawn: the camera, what to follow, the window and the floor.
#[derive(Debug, Clone)]
pub struct Drawing {
    geoms: Vec<GeomInfo>,
    camera: Camera,
    /// Side view: the geoms of the root body, whose mean x the window follows.
    follow: Option<usize>,
    /// Window half-width, and y range, in screen units (side view: relative to the root's x).
    half_width: f64,
    y_range: [f64; 2],
    /// Fixed camera: the window's centre.
    center: [f64; 2],
    /// Distance between floor ticks (side view).
    tick: f64,
}

impl Drawing {
    /// Frames the model of `batch` from its reference pose (one kinematics call).
    pub fn new(batch: &mut GymBatch) -> Result<Drawing> {
        let info = batch.info().clone();
        let planar = ["rootx", "rootz"].iter().all(|j| info.joints.iter().any(|n| n == j));
        let poses = batch.geom_poses(&info.qpos0)?;
        Ok(Drawing::framed(info.geoms, planar, &poses))
    }

    /// The drawing of `geoms` framed around the pose `poses` (one row of 12 per geom).
    fn framed(geoms: Vec<GeomInfo>, planar: bool, poses: &[f64]) -> Drawing {
        let camera = if planar { Camera::SIDE } else { Camera::orbit(135.0, -25.0) };
        let mut d = Drawing {
            geoms,
            camera,
            follow: None,
            half_width: 1.0,
            y_range: [-1.0, 1.0],
            center: [0.0, 0.0],
            tick: 0.5,
        };
        if planar {
            let root = d.geoms.iter().position(|g| g.body >= 1 && g.kind != PLANE);
            d.follow = root.map(|i| d.geoms[i].body);
        }
        // The reference pose's extent on the screen, planes left out.
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for s in d.shapes(poses, None, false) {
            let (pts, r) = outline(&s);
            for p in pts {
                for k in 0..2 {
                    lo[k] = lo[k].min(p[k] - r);
                    hi[k] = hi[k].max(p[k] + r);
                }
            }
        }
        if !lo[0].is_finite() {
            (lo, hi) = ([-1.0, -1.0], [1.0, 1.0]);
        }
        if planar {
            let cx = d.root_x(poses);
            let height = hi[1].max(0.1) * 1.25;
            d.half_width = (1.25 * height).max(1.5 * (hi[0] - cx).max(cx - lo[0]));
            d.y_range = [-0.15 * height, height];
            d.tick = nice_step(d.half_width / 4.0);
        } else {
            let size = (hi[0] - lo[0]).max(hi[1] - lo[1]) * 0.6 + 1e-3;
            d.center = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
            d.half_width = size;
            d.y_range = [d.center[1] - size * 0.75, d.center[1] + size * 0.75];
        }
        d
    }

    /// The mean x of the followed body's geoms.
    fn root_x(&self, poses: &[f64]) -> f64 {
        let Some(body) = self.follow else { return 0.0 };
        let xs: Vec<f64> =
            (0..self.geoms.len()).filter(|&i| self.geoms[i].body == body).map(|i| poses[12 * i]).collect();
        xs.iter().sum::<f64>() / xs.len().max(1) as f64
    }

    /// Frames of `qpos` (rows of `nq`), one kinematics call for all of them.
    pub fn frames(&self, batch: &mut GymBatch, qpos: &[f64]) -> Result<Vec<Frame>> {
        let g = self.geoms.len();
        let poses = batch.geom_poses(qpos)?;
        Ok(poses.chunks_exact(12 * g.max(1)).map(|p| self.frame_of(p)).collect())
    }

    /// The frame of one set of geom poses (12 values a geom).
    pub fn frame_of(&self, poses: &[f64]) -> Frame {
        let view = match self.follow {
            Some(_) => {
                let cx = self.root_x(poses);
                [cx - self.half_width, self.y_range[0], cx + self.half_width, self.y_range[1]]
            }
            None => [
                self.center[0] - self.half_width,
                self.y_range[0],
                self.center[0] + self.half_width,
                self.y_range[1],
            ],
        };
        let mut shapes = Vec::new();
        if self.follow.is_some() {
            shapes.extend(self.floor(poses, view));
        }
        shapes.extend(self.shapes(poses, Some(view), true));
        Frame { view, shapes }
    }

    /// The side view's floor: a band at each plane's height, and ticks every `tick` metres.
    fn floor(&self, poses: &[f64], view: [f64; 4]) -> Vec<Shape> {
        let mut out = Vec::new();
        for (i, g) in self.geoms.iter().enumerate().filter(|(_, g)| g.kind == PLANE) {
            let z = poses[12 * i + 2];
            let c = shade(g.rgba, 0.55);
            let w = (view[3] - view[1]) * 0.012;
            out.push(Frame::rect(view[0], view[1], view[2], z, shade(g.rgba, 0.92)));
            out.push(Shape::Line { from: [view[0], z], to: [view[2], z], width: w, color: c });
            let first = (view[0] / self.tick).floor() as i64;
            let last = (view[2] / self.tick).ceil() as i64;
            for k in first..=last {
                let x = k as f64 * self.tick;
                let len = if k % 2 == 0 { 4.0 } else { 2.0 } * w;
                out.push(Shape::Line { from: [x, z], to: [x, z - len], width: w * 0.6, color: c });
            }
        }
        out
    }

    /// Every visible geom but the side view's planes (and any plane unless `planes`), far
    /// first; `view` (when known) culls what lies wholly outside it.
    fn shapes(&self, poses: &[f64], view: Option<[f64; 4]>, planes: bool) -> Vec<Shape> {
        let cam = self.camera;
        let mut out: Vec<(f64, Shape)> = Vec::new();
        for (i, g) in self.geoms.iter().enumerate() {
            if g.group > 2 || g.rgba[3] <= 0.0 || (g.kind == PLANE && (self.follow.is_some() || !planes)) {
                continue;
            }
            let p = &poses[12 * i..12 * i + 12];
            let pose = Pose { pos: [p[0], p[1], p[2]], mat: &p[3..12] };
            // Neighbouring bodies a shade apart, so limbs of one colour stay apart.
            let color = shade(g.rgba, if g.body % 2 == 0 { 0.8 } else { 1.0 });
            let s = g.size;
            let shape = match g.kind {
                SPHERE => Shape::Circle { center: cam.project(pose.pos), radius: s[0], color },
                CAPSULE => Shape::Capsule {
                    from: cam.project(pose.at([0.0, 0.0, -s[1]])),
                    to: cam.project(pose.at([0.0, 0.0, s[1]])),
                    radius: s[0],
                    color,
                },
                PLANE => {
                    let (hx, hy) = (if s[0] > 0.0 { s[0] } else { 5.0 }, if s[1] > 0.0 { s[1] } else { 5.0 });
                    let c = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]];
                    let points = c.iter().map(|q| cam.project(pose.at([q[0], q[1], 0.0]))).collect();
                    out.push((f64::NEG_INFINITY, Shape::Polygon { points, color: shade(g.rgba, 0.92) }));
                    continue;
                }
                kind => {
                    let local = solid_outline(kind, s, g.aabb);
                    let pts: Vec<[f64; 2]> = local.iter().map(|q| cam.project(pose.at(*q))).collect();
                    Shape::Polygon { points: hull(pts), color }
                }
            };
            if let Some(v) = view {
                let (pts, r) = outline(&shape);
                let outside = pts.iter().all(|q| q[0] + r < v[0])
                    || pts.iter().all(|q| q[0] - r > v[2])
                    || pts.iter().all(|q| q[1] + r < v[1])
                    || pts.iter().all(|q| q[1] - r > v[3]);
                if outside {
                    continue;
                }
            }
            out.push((cam.depth(pose.pos), shape));
        }
        // Far first: the largest depth along the viewing direction is drawn first.
        out.sort_by(|a, b| b.0.total_cmp(&a.0));
        let (planes, rest): (Vec<_>, Vec<_>) = out.into_iter().partition(|x| x.0 == f64::NEG_INFINITY);
        planes.into_iter().chain(rest).map(|x| x.1).collect()
    }
}

/// Points on the surface of a solid geom, in its own frame, whose hull is its outline.
fn solid_outline(kind: u8, s: [f64; 3], aabb: [f64; 6]) -> Vec<[f64; 3]> {
    let corners = |c: [f64; 3], h: [f64; 3]| -> Vec<[f64; 3]> {
        (0..8)
            .map(|k| {
                let sg = |b: usize| if k >> b & 1 == 1 { 1.0 } else { -1.0 };
                [c[0] + sg(0) * h[0], c[1] + sg(1) * h[1], c[2] + sg(2) * h[2]]
            })
            .collect()
    };
    let ring = |r: f64, z: f64| -> Vec<[f64; 3]> {
        (0..16)
            .map(|k| {
                let t = k as f64 * std::f64::consts::TAU / 16.0;
                [r * t.cos(), r * t.sin(), z]
            })
            .collect()
    };
    match kind {
        BOX => corners([0.0; 3], s),
        CYLINDER => ring(s[0], -s[1]).into_iter().chain(ring(s[0], s[1])).collect(),
        ELLIPSOID => {
            let mut pts = Vec::new();
            for i in 0..8 {
                let lat = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * (i as f64 + 0.5) / 8.0;
                for q in ring(1.0, 0.0) {
                    pts.push([q[0] * lat.cos() * s[0], q[1] * lat.cos() * s[1], lat.sin() * s[2]]);
                }
            }
            pts
        }
        _ => corners([aabb[0], aabb[1], aabb[2]], [aabb[3], aabb[4], aabb[5]]),
    }
}

/// The points of a shape and the radius drawn around them (for extents and culling).
fn outline(s: &Shape) -> (Vec<[f64; 2]>, f64) {
    match s {
        Shape::Circle { center, radius, .. } => (vec![*center], *radius),
        Shape::Capsule { from, to, radius, .. } => (vec![*from, *to], *radius),
        Shape::Line { from, to, width, .. } => (vec![*from, *to], width / 2.0),
        Shape::Polygon { points, .. } | Shape::Polyline { points, .. } => (points.clone(), 0.0),
        Shape::Image { at, size, .. } => (vec![*at, [at[0] + size[0], at[1] + size[1]]], 0.0),
    }
}

/// The convex hull (Andrew's monotone chain), counter-clockwise.
fn hull(mut p: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let turn =
        |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut h: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = h.len();
        let pts: Box<dyn Iterator<Item = &[f64; 2]>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in pts {
            while h.len() >= start + 2 && turn(h[h.len() - 2], h[h.len() - 1], q) <= 0.0 {
                h.pop();
            }
            h.push(q);
        }
        h.pop();
    }
    h
}

/// `rgba`'s colour, multiplied by `k` (k < 1 darkens) and blended over white by its alpha.
fn shade(rgba: [f64; 4], k: f64) -> Color {
    let a = rgba[3].clamp(0.0, 1.0);
    let c = |v: f64| ((a * (v * k).clamp(0.0, 1.0) + (1.0 - a)) * 255.0).round() as u8;
    Color([c(rgba[0]), c(rgba[1]), c(rgba[2])])
}

/// 1, 2 or 5 times a power of ten, at least `x`.
fn nice_step(x: f64) -> f64 {
    let p = 10f64.powf(x.max(1e-6).log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|v| *v >= x).unwrap_or(10.0 * p)
}

/// Workers kept for drawing, one per Gymnasium id, so the annotator page does not start
/// Python for every segment. A worker that died is replaced once per request.
#[derive(Debug, Default)]
pub struct DrawPool {
    workers: Mutex<HashMap<String, Arc<Mutex<GymEnv>>>>,
}

impl DrawPool {
    /// An empty pool.
    pub fn new() -> DrawPool {
        DrawPool::default()
    }

    /// The process id of the pool's worker for `env`, if one runs.
    pub fn worker_pid(&self, env: &str) -> Option<u32> {
        let id = env.strip_prefix(PREFIX).unwrap_or(env);
        let map = self.workers.lock().unwrap_or_else(|p| p.into_inner());
        map.get(id).map(|w| w.lock().unwrap_or_else(|p| p.into_inner()).pid())
    }

    /// The frames of `states` (rows of `qpos ++ qvel`) of `env` (`gym:<id>`).
    pub fn frames(&self, env: &str, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        let id = env.strip_prefix(PREFIX).unwrap_or(env);
        match self.draw_once(id, states)? {
            // The worker died and left the pool: a fresh one tries once more.
            (_, true) => self.draw_once(id, states)?.0,
            (got, false) => got,
        }
    }

    /// One try with the pool's worker for `id` (started if there is none): the answer, and
    /// whether the worker died (it is then out of the pool).
    fn draw_once(&self, id: &str, states: &[Vec<f64>]) -> Result<(Result<Vec<Frame>>, bool)> {
        let worker = {
            let mut map = self.workers.lock().unwrap_or_else(|p| p.into_inner());
            match map.get(id) {
                Some(w) => w.clone(),
                None => {
                    let w = Arc::new(Mutex::new(GymEnv::spawn(id)?));
                    map.insert(id.to_string(), w.clone());
                    w
                }
            }
        };
        let (got, dead) = {
            let mut w = worker.lock().unwrap_or_else(|p| p.into_inner());
            let got = w.frames_of(states);
            (got, w.is_dead())
        };
        if dead {
            self.workers.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
        }
        Ok((got, dead))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(kind: u8, size: [f64; 3], body: usize) -> GeomInfo {
        GeomInfo {
            kind,
            size,
            rgba: [0.8, 0.6, 0.4, 1.0],
            group: 0,
            body,
            aabb: [0.0, 0.0, 0.0, 0.1, 0.1, 0.1],
        }
    }

    const EYE: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

    fn pose(pos: [f64; 3], mat: [f64; 9]) -> Vec<f64> {
        pos.into_iter().chain(mat).collect()
    }

    #[test]
    fn a_side_view_capsule_spans_its_axis_and_the_window_follows_the_root() {
        // A floor and a capsule along world z (its own z axis) at x = 3, z = 1.
        let geoms = vec![geom(PLANE, [20.0, 20.0, 0.1], 0), geom(CAPSULE, [0.05, 0.2, 0.0], 1)];
        let at = |x: f64| [pose([0.0; 3], EYE), pose([x, 0.0, 1.0], EYE)].concat();
        let d = Drawing::framed(geoms, true, &at(0.0));
        let f = d.frame_of(&at(3.0));
        let cap = f.shapes.iter().find_map(|s| match s {
            Shape::Capsule { from, to, radius, .. } => Some((*from, *to, *radius)),
            _ => None,
        });
        let (from, to, r) = cap.expect("the capsule is drawn");
        assert_eq!((from, to, r), ([3.0, 0.8], [3.0, 1.2], 0.05));
        assert!(((f.view[0] + f.view[2]) / 2.0 - 3.0).abs() < 1e-12, "centred on the root: {:?}", f.view);
        assert!(f.view[3] > 1.25 && f.view[1] < 0.0, "the robot and the floor fit: {:?}", f.view);
        assert!(f.view[2] - f.view[0] < 5.0, "framed on the robot, not the floor: {:?}", f.view);
        // The ticks are at fixed world x: a step forward moves them against the window.
        let ticks = |f: &Frame| -> Vec<f64> {
            f.shapes
                .iter()
                .filter_map(|s| match s {
                    Shape::Line { from, to, .. } if from[0] == to[0] => Some(from[0]),
                    _ => None,
                })
                .collect()
        };
        let t = ticks(&f);
        assert!(t.len() >= 4 && t.iter().all(|x| ((x / d.tick).round() * d.tick - x).abs() < 1e-9));
    }

    #[test]
    fn a_rotated_box_is_the_hull_of_its_corners() {
        // A unit half-size box rotated 45° about y, seen from the side: a diamond.
        let c = std::f64::consts::FRAC_1_SQRT_2;
        let rot = [c, 0.0, c, 0.0, 1.0, 0.0, -c, 0.0, c];
        let geoms = vec![geom(BOX, [1.0, 1.0, 1.0], 1)];
        let d = Drawing::framed(geoms, true, &pose([0.0; 3], rot));
        let shapes = d.shapes(&pose([0.0; 3], rot), None, true);
        let Shape::Polygon { points, .. } = &shapes[0] else { panic!("a polygon: {shapes:?}") };
        assert_eq!(points.len(), 4, "{points:?}");
        let s2 = std::f64::consts::SQRT_2;
        for p in points {
            assert!((p[0].abs() + p[1].abs() - s2).abs() < 1e-12, "{p:?}");
        }
    }

    #[test]
    fn orbit_axes_are_orthonormal_and_far_geoms_come_first() {
        let cam = Camera::orbit(135.0, -25.0);
        for (a, b) in [(cam.right, cam.up), (cam.up, cam.forward), (cam.right, cam.forward)] {
            assert!(dot(a, b).abs() < 1e-12);
        }
        for v in [cam.right, cam.up, cam.forward] {
            assert!((dot(v, v) - 1.0).abs() < 1e-12);
        }
        let geoms = vec![geom(SPHERE, [0.1, 0.0, 0.0], 1), geom(SPHERE, [0.2, 0.0, 0.0], 2)];
        // Geom 1 sits further along the viewing direction than geom 0.
        let near = [0.0; 3];
        let far = [cam.forward[0], cam.forward[1], cam.forward[2]];
        let poses = [pose(near, EYE), pose(far, EYE)].concat();
        let d = Drawing::framed(geoms, false, &poses);
        let shapes = d.shapes(&poses, None, true);
        assert!(matches!(shapes[0], Shape::Circle { radius, .. } if radius == 0.2), "{shapes:?}");
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(0.6), 1.0);
        assert_eq!(nice_step(0.15), 0.2);
        assert_eq!(nice_step(3.0), 5.0);
    }
}

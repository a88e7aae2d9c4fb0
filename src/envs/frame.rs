//! Drawable frames: a few vector shapes in world coordinates (y up) that the browser draws on a
//! canvas, so segments play without video files. General enough for the built-in envs and for
//! the capsules of planar MuJoCo robots; an environment with no vector drawing (a Gymnasium one
//! that is not MuJoCo) sends its renderer's picture as one image shape.

use serde::{Deserialize, Serialize};

/// An RGB colour, `#rrggbb` in JSON.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Color(pub [u8; 3]);

/// One shape of a frame. All coordinates are world units, y pointing up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Shape {
    /// A straight segment of a given stroke width.
    Line {
        /// Start point.
        from: [f64; 2],
        /// End point.
        to: [f64; 2],
        /// Stroke width in world units.
        width: f64,
        /// Colour.
        color: Color,
    },
    /// A filled disc.
    Circle {
        /// Centre.
        center: [f64; 2],
        /// Radius.
        radius: f64,
        /// Colour.
        color: Color,
    },
    /// A filled capsule (a segment swept by a disc), as MuJoCo's capsule geoms seen from the side.
    Capsule {
        /// One end of the axis.
        from: [f64; 2],
        /// The other end of the axis.
        to: [f64; 2],
        /// Radius.
        radius: f64,
        /// Colour.
        color: Color,
    },
    /// A filled polygon.
    Polygon {
        /// Vertices in order.
        points: Vec<[f64; 2]>,
        /// Colour.
        color: Color,
    },
    /// An open polyline (e.g. a terrain profile).
    Polyline {
        /// Vertices in order.
        points: Vec<[f64; 2]>,
        /// Stroke width in world units.
        width: f64,
        /// Colour.
        color: Color,
    },
    /// A picture (an environment's own rendering, where it has no vector drawing): a PNG as
    /// a `data:` URL, its lower-left corner at `at`, `size` world units wide and high.
    Image {
        /// Lower-left corner.
        at: [f64; 2],
        /// Width and height.
        size: [f64; 2],
        /// `data:image/png;base64,...`
        png: String,
    },
}

/// A picture of one state: a view box and shapes drawn in order (later on top).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// `[x_min, y_min, x_max, y_max]` of the region to show.
    pub view: [f64; 4],
    /// Shapes, back to front.
    pub shapes: Vec<Shape>,
}

impl Frame {
    /// An axis-aligned filled rectangle as a polygon.
    pub fn rect(x0: f64, y0: f64, x1: f64, y1: f64, color: Color) -> Shape {
        Shape::Polygon { points: vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]], color }
    }
}

impl Serialize for Color {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let [r, g, b] = self.0;
        s.serialize_str(&format!("#{r:02x}{g:02x}{b:02x}"))
    }
}

impl<'de> Deserialize<'de> for Color {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        let hex = s.strip_prefix('#').filter(|h| h.len() == 6);
        let parse = |h: &str| -> Option<Color> {
            let v = u32::from_str_radix(h, 16).ok()?;
            Some(Color([(v >> 16) as u8, (v >> 8) as u8, v as u8]))
        };
        hex.and_then(parse).ok_or_else(|| serde::de::Error::custom(format!("colour {s:?} is not #rrggbb")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_serialize_with_kind_tags_and_hex_colours() {
        let f = Frame {
            view: [0.0, 0.0, 1.0, 1.0],
            shapes: vec![Shape::Circle { center: [0.5, 0.25], radius: 0.1, color: Color([255, 8, 0]) }],
        };
        let json = serde_json::to_string(&f).unwrap();
        assert_eq!(
            json,
            r##"{"view":[0.0,0.0,1.0,1.0],"shapes":[{"kind":"circle","center":[0.5,0.25],"radius":0.1,"color":"#ff0800"}]}"##
        );
        let back: Frame = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
        assert!(serde_json::from_str::<Color>("\"red\"").is_err());
    }

    #[test]
    fn every_env_frame_shows_its_moving_part_inside_the_view() {
        for name in crate::envs::ENV_NAMES {
            let mut env = crate::envs::make(name).unwrap();
            env.reset(1).unwrap();
            let f = env.frame().unwrap();
            let [x0, y0, x1, y1] = f.view;
            let inside = |p: [f64; 2]| p[0] >= x0 && p[0] <= x1 && p[1] >= y0 && p[1] <= y1;
            let moving = f.shapes.iter().rev().find_map(|s| match s {
                Shape::Circle { center, .. } => Some(*center),
                Shape::Capsule { to, .. } => Some(*to),
                _ => None,
            });
            assert!(moving.is_some_and(inside), "{name}: {moving:?} outside {:?}", f.view);
        }
    }
}

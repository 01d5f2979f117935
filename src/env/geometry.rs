//! Geometry in the Matterport3D simulator's conventions.
//!
//! - Positions are the translation column of a viewpoint's `pose` (`pose[3], pose[7],
//!   pose[11]`), in metres, z up.
//! - *Heading* is measured from the +y axis, clockwise (turning right) positive, so a target
//!   straight along +x has heading +90°. *Elevation* is positive looking up.
//! - The 36 discrete views of a panorama: index `ix` looks at heading `(ix mod 12)·30°` and
//!   elevation `(ix div 12 − 1)·30°` (0–11 down, 12–23 level, 24–35 up).

use nalgebra::{Point3, Vector3};
use std::f64::consts::{PI, TAU};

/// Heading of the direction `v` (simulator convention), in `[0, 2π)`.
pub fn heading_of(v: &Vector3<f64>) -> f64 {
    // atan2(x, y): zero along +y, growing towards +x (clockwise seen from above).
    wrap_tau(v.x.atan2(v.y))
}

/// Elevation of the direction `v`, in `[-π/2, π/2]`, positive up.
pub fn elevation_of(v: &Vector3<f64>) -> f64 {
    v.z.atan2(v.x.hypot(v.y))
}

/// Heading from `from` towards `to`.
pub fn heading_between(from: &Point3<f64>, to: &Point3<f64>) -> f64 {
    heading_of(&(to - from))
}

/// Elevation from `from` towards `to`.
pub fn elevation_between(from: &Point3<f64>, to: &Point3<f64>) -> f64 {
    elevation_of(&(to - from))
}

/// Wrap an angle into `[0, 2π)`.
pub fn wrap_tau(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    // rem_euclid can return exactly TAU for tiny negative inputs through rounding.
    if r >= TAU {
        0.0
    } else {
        r
    }
}

/// Wrap an angle into `(-π, π]`.
pub fn wrap_pi(a: f64) -> f64 {
    let r = wrap_tau(a);
    if r > PI {
        r - TAU
    } else {
        r
    }
}

/// The turn from the agent's `heading` to `target_heading`, in `(-π, π]`; positive = right.
pub fn relative_heading(heading: f64, target_heading: f64) -> f64 {
    wrap_pi(target_heading - heading)
}

/// The unit direction vector for a heading/elevation pair (inverse of
/// [`heading_of`]/[`elevation_of`]).
pub fn direction(heading: f64, elevation: f64) -> Vector3<f64> {
    let c = elevation.cos();
    Vector3::new(heading.sin() * c, heading.cos() * c, elevation.sin())
}

/// The discrete view index (0–35) nearest to a heading/elevation pair.
pub fn view_index(heading: f64, elevation: f64) -> u8 {
    let h = (wrap_tau(heading) / (PI / 6.0)).round() as i64 % 12;
    let e = ((elevation / (PI / 6.0)).round() as i64).clamp(-1, 1) + 1;
    (e * 12 + h) as u8
}

/// Heading (radians) at the centre of discrete view `ix`.
pub fn view_heading(ix: u8) -> f64 {
    f64::from(ix % 12) * PI / 6.0
}

/// Elevation (radians) at the centre of discrete view `ix`.
pub fn view_elevation(ix: u8) -> f64 {
    (f64::from(ix / 12) - 1.0) * PI / 6.0
}

/// REVERIE's discrete views (`BBoxes.json`'s `bbox2d`): 640 × 480 pixels, vertical field
/// of view 60°, as rendered by the Matterport3D simulator.
pub const VIEW_WIDTH_PX: f64 = 640.0;
pub const VIEW_HEIGHT_PX: f64 = 480.0;
pub const VIEW_VFOV_DEG: f64 = 60.0;

/// The direction (heading, elevation; radians, heading in `[0, 2π)`) of pixel `(x, y)` of
/// discrete view `ix` (pinhole camera, [`VIEW_WIDTH_PX`] × [`VIEW_HEIGHT_PX`],
/// [`VIEW_VFOV_DEG`]; `y` grows downwards).
pub fn pixel_direction(ix: u8, x: f64, y: f64) -> (f64, f64) {
    let f = (VIEW_HEIGHT_PX / 2.0) / (VIEW_VFOV_DEG.to_radians() / 2.0).tan();
    let (h, e) = (view_heading(ix), view_elevation(ix));
    let forward = direction(h, e);
    let right = Vector3::new(h.cos(), -h.sin(), 0.0);
    let up = right.cross(&forward);
    let ray = forward + right * ((x - VIEW_WIDTH_PX / 2.0) / f) + up * ((VIEW_HEIGHT_PX / 2.0 - y) / f);
    (wrap_tau(heading_of(&ray)), elevation_of(&ray))
}

/// The four 90° sectors around the agent used by the paper's perception text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Sector {
    Front,
    Right,
    Back,
    Left,
}

impl Sector {
    pub const ALL: [Sector; 4] = [Sector::Front, Sector::Right, Sector::Back, Sector::Left];

    /// The sector that a direction at `target_heading` falls in for an agent facing
    /// `heading`: front is within ±45°, right is 45°–135° clockwise, and so on. A direction
    /// exactly on a boundary goes to the sector clockwise of it.
    pub fn of(heading: f64, target_heading: f64) -> Sector {
        let rel = wrap_tau(target_heading - heading + PI / 4.0);
        match (rel / (PI / 2.0)) as u8 {
            0 => Sector::Front,
            1 => Sector::Right,
            2 => Sector::Back,
            _ => Sector::Left,
        }
    }

    /// The sector of discrete view `ix` for an agent facing `heading`.
    pub fn of_view(heading: f64, ix: u8) -> Sector {
        Sector::of(heading, view_heading(ix))
    }

    pub fn name(self) -> &'static str {
        match self {
            Sector::Front => "front",
            Sector::Right => "right",
            Sector::Back => "back",
            Sector::Left => "left",
        }
    }
}

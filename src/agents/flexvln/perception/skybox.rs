//! Views rendered from a Matterport3D skybox (the six `<vp>_skybox{0..5}_sami.jpg` faces).
//!
//! FlexVLN shows the MLLM four level views with a 90° field of view: front, right, back and
//! left of the agent ([`Skybox::four_views`]). [`Skybox::render`] is the general pinhole
//! camera: for each output pixel it computes the world ray, picks the cube face by the
//! dominant axis and samples that face bilinearly (clamped to the face's edge texels, like
//! the simulator's `GL_CLAMP_TO_EDGE`).
//!
//! # Frames
//!
//! World directions follow [`crate::env::geometry`]: x east, y north, z up; *heading* from
//! +y, clockwise positive; *elevation* up positive ([`direction`]).
//!
//! The *skybox frame* is the frame the faces are laid out in: face 1 looks along its +y
//! (heading 0), face 2 along +x (heading 90°), face 3 along −y, face 4 along −x, face 0 up
//! (+z), face 5 down. A skybox's [yaw offset](Skybox::with_yaw_offset) is the world heading
//! at which face 1's centre lies (default 0): a world direction at heading `h` is looked up
//! at heading `h − yaw` in the skybox frame. [`pose_yaw`] gives that offset for a viewpoint
//! from its connectivity `pose`.
//!
//! # Face orientation
//!
//! Every face is an image seen from *inside* the cube, not mirrored: for the four side faces
//! image up is world up and columns run left to right clockwise seen from above; the up and
//! down faces are what a camera facing face 1 (heading 0) sees after pitching straight up or
//! down (so its image right is face 2's side). In [`FACE_AXES`] (skybox frame):
//!
//! | face | looks at        | column → (right) | row ↓ (down) | top edge borders | left edge borders |
//! |------|-----------------|------------------|--------------|------------------|-------------------|
//! | 0    | up, +z          | +x               | +y           | face 3 (back)    | face 4            |
//! | 1    | heading 0, +y   | +x               | −z           | face 0           | face 4            |
//! | 2    | heading 90°, +x | −y               | −z           | face 0           | face 1            |
//! | 3    | heading 180°, −y| −x               | −z           | face 0           | face 2            |
//! | 4    | heading 270°, −x| +y               | −z           | face 0           | face 3            |
//! | 5    | down, −z        | +x               | −y           | face 1 (front)   | face 4            |
//!
//! (The up face's *bottom* edge borders face 1, the down face's bottom edge borders face 3.)
//! This is the GL cube map of the Matterport3D simulator (`+X`=2, `−X`=4, `+Y`=0, `−Y`=5,
//! `+Z`=1, `−Z`=3, images uploaded top row first) with GL cube coordinates
//! `(x, y, z)_GL = (x, z, y)_skybox`, put through the OpenGL cube-map face table
//! (`+X: s=−z, t=−y`, `+Y: s=x, t=z`, `+Z: s=x, t=−y`, …): `s` is the column, `t` the row.
//! With `(x, z, y)` swapped that table reads exactly as above. The simulator then renders a
//! left-handed camera (it reads the GL framebuffer bottom row first without flipping), so
//! its views are these faces un-mirrored. The table is the single place to change should a
//! real skybox show otherwise.

use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};

use image::{ImageEncoder, RgbImage};
use nalgebra::{Rotation3, Vector3};

use crate::env::geometry::{direction, heading_of};

/// Per face, in the skybox frame: `[normal, right, down]`: the direction the face's centre
/// looks at, the direction its columns increase towards and the direction its rows increase
/// towards (see the module docs). `right × down = normal` for every face (not mirrored).
pub const FACE_AXES: [[[f64; 3]; 3]; 6] = [
    [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],    // 0: up
    [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],   // 1: heading 0
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],  // 2: heading 90°
    [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], // 3: heading 180°
    [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],  // 4: heading 270°
    [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],  // 5: down
];

/// The file name of face `face` of viewpoint `viewpoint`: `<vp>_skybox<face>_sami.jpg`.
pub fn face_file_name(viewpoint: &str, face: usize) -> String {
    format!("{viewpoint}_skybox{face}_sami.jpg")
}

/// The yaw offset (for [`Skybox::with_yaw_offset`]) of a viewpoint from its connectivity
/// `pose` (16 numbers, row-major 4×4): the world heading of face 1's centre.
///
/// Derived from the simulator's renderer (model matrix = the pose's rotation `R`, view =
/// `Rx(e − 90°)·Rz(180° + h)`, framebuffer read without a flip): the GL cube coordinates of
/// world direction `d` are `−Rᵀd`, so face 1 (`+Z`) lies along `−R·ẑ`, minus the pose's third
/// column. Only the rotation about z is kept (MP3D poses tilt by about a degree). Not yet
/// checked against real skybox images. `None` if `pose` has fewer than 12 numbers or the
/// column is vertical.
pub fn pose_yaw(pose: &[f64]) -> Option<f64> {
    if pose.len() < 12 {
        return None;
    }
    let v = Vector3::new(-pose[2], -pose[6], 0.0);
    (v.norm() > 1e-9).then(|| heading_of(&v))
}

/// A skybox could not be loaded or built.
#[derive(Debug, thiserror::Error)]
pub enum SkyboxError {
    #[error("missing skybox face {}", path.display())]
    Missing { path: PathBuf },
    #[error("cannot read skybox face {}: {source}", path.display())]
    Decode {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("skybox face {face} is {width}x{height}: faces must be square")]
    NotSquare { face: usize, width: u32, height: u32 },
    #[error("skybox face {face} is {size}x{size}, face 0 is {expected}x{expected}: faces must have the same size")]
    SizeMismatch { face: usize, size: u32, expected: u32 },
    #[error("skybox faces are empty (0x0)")]
    Empty,
    #[error("skybox face {}: {reason}", path.display())]
    Invalid { path: PathBuf, reason: String },
}

/// The six faces of one viewpoint's skybox (see the module docs for their orientation).
#[derive(Debug, Clone)]
pub struct Skybox {
    faces: [RgbImage; 6],
    /// World heading of face 1's centre (radians).
    yaw: f64,
    /// World → skybox frame (rotation about z by `yaw`).
    to_skybox: Rotation3<f64>,
}

impl Skybox {
    /// Load `<dir>/<viewpoint>_skybox{0..5}_sami.jpg` (`dir` is the scan's
    /// `matterport_skybox_images/` folder). Errors name the missing or unreadable file.
    pub fn load(dir: &Path, viewpoint: &str) -> Result<Skybox, SkyboxError> {
        let paths: Vec<PathBuf> = (0..6).map(|i| dir.join(face_file_name(viewpoint, i))).collect();
        let mut faces = Vec::with_capacity(6);
        for path in &paths {
            if !path.is_file() {
                return Err(SkyboxError::Missing { path: path.clone() });
            }
            let img = image::ImageReader::open(path)
                .map_err(|e| SkyboxError::Decode {
                    path: path.clone(),
                    source: image::ImageError::IoError(e),
                })?
                .with_guessed_format()
                .map_err(|e| SkyboxError::Decode {
                    path: path.clone(),
                    source: image::ImageError::IoError(e),
                })?
                .decode()
                .map_err(|source| SkyboxError::Decode {
                    path: path.clone(),
                    source,
                })?;
            faces.push(img.into_rgb8());
        }
        let faces: [RgbImage; 6] = faces.try_into().expect("six faces");
        Skybox::from_faces(faces).map_err(|e| {
            let face = match e {
                SkyboxError::NotSquare { face, .. } | SkyboxError::SizeMismatch { face, .. } => face,
                _ => 0,
            };
            SkyboxError::Invalid {
                path: paths[face].clone(),
                reason: e.to_string(),
            }
        })
    }

    /// A skybox from six faces in file order (0 up, 1–4 the sides clockwise from heading 0,
    /// 5 down): all square and of the same size.
    pub fn from_faces(faces: [RgbImage; 6]) -> Result<Skybox, SkyboxError> {
        let expected = faces[0].width();
        for (face, img) in faces.iter().enumerate() {
            let (width, height) = img.dimensions();
            if width != height {
                return Err(SkyboxError::NotSquare { face, width, height });
            }
            if width != expected {
                return Err(SkyboxError::SizeMismatch {
                    face,
                    size: width,
                    expected,
                });
            }
        }
        if expected == 0 {
            return Err(SkyboxError::Empty);
        }
        Ok(Skybox {
            faces,
            yaw: 0.0,
            to_skybox: Rotation3::identity(),
        })
    }

    /// The same skybox with face 1's centre at world heading `yaw` (radians), e.g.
    /// [`pose_yaw`] of the viewpoint's pose.
    pub fn with_yaw_offset(mut self, yaw: f64) -> Skybox {
        self.yaw = yaw;
        // Rotating counter-clockwise about z by `yaw` lowers a heading by `yaw`.
        self.to_skybox = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        self
    }

    /// The yaw offset (radians): the world heading of face 1's centre.
    pub fn yaw_offset(&self) -> f64 {
        self.yaw
    }

    /// The faces, in file order.
    pub fn faces(&self) -> &[RgbImage; 6] {
        &self.faces
    }

    /// Side length of a face in pixels.
    pub fn face_size(&self) -> u32 {
        self.faces[0].width()
    }

    /// The colour seen along world direction `dir` (any length; bilinear within the face,
    /// clamped to its edge texels). The zero vector gives black.
    pub fn sample(&self, dir: &Vector3<f64>) -> [u8; 3] {
        let c = self.sample_f(dir);
        [to_u8(c[0]), to_u8(c[1]), to_u8(c[2])]
    }

    fn sample_f(&self, dir: &Vector3<f64>) -> [f64; 3] {
        let q = self.to_skybox * dir;
        // The dominant axis: the face whose normal has the largest dot product.
        let mut best = 0;
        let mut best_dot = f64::NEG_INFINITY;
        for (i, axes) in FACE_AXES.iter().enumerate() {
            let d = dot(&q, &axes[0]);
            if d > best_dot {
                best = i;
                best_dot = d;
            }
        }
        if best_dot <= 0.0 || !best_dot.is_finite() {
            return [0.0; 3];
        }
        let axes = &FACE_AXES[best];
        let sc = dot(&q, &axes[1]) / best_dot;
        let tc = dot(&q, &axes[2]) / best_dot;
        self.bilinear(best, sc, tc)
    }

    /// Bilinear sample of face `f` at face coordinates `sc`, `tc` in `[-1, 1]` (left/top edge
    /// at −1; texel centres at `(i + ½)/n`).
    fn bilinear(&self, f: usize, sc: f64, tc: f64) -> [f64; 3] {
        let img = &self.faces[f];
        let n = img.width();
        let nf = f64::from(n);
        let max = nf - 1.0;
        let x = ((sc + 1.0) * 0.5 * nf - 0.5).clamp(0.0, max);
        let y = ((tc + 1.0) * 0.5 * nf - 0.5).clamp(0.0, max);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as u32, y0 as u32);
        let (x1, y1) = ((x0 + 1).min(n - 1), (y0 + 1).min(n - 1));
        let (p00, p10) = (img.get_pixel(x0, y0).0, img.get_pixel(x1, y0).0);
        let (p01, p11) = (img.get_pixel(x0, y1).0, img.get_pixel(x1, y1).0);
        let mut out = [0.0; 3];
        for (k, o) in out.iter_mut().enumerate() {
            let top = f64::from(p00[k]) * (1.0 - fx) + f64::from(p10[k]) * fx;
            let bottom = f64::from(p01[k]) * (1.0 - fx) + f64::from(p11[k]) * fx;
            *o = top * (1.0 - fy) + bottom * fy;
        }
        out
    }

    /// A `width`×`height` pinhole view at `heading`/`elevation` (radians, world frame), with a
    /// horizontal field of view of `hfov_deg` degrees (vertical from the aspect ratio) and no
    /// roll: image right is level (heading + 90°), image up is `right × forward`.
    pub fn render(&self, heading: f64, elevation: f64, width: u32, height: u32, hfov_deg: f64) -> RgbImage {
        let mut out = RgbImage::new(width, height);
        if width == 0 || height == 0 {
            return out;
        }
        let forward = direction(heading, elevation);
        let right = direction(heading + FRAC_PI_2, 0.0);
        let up = right.cross(&forward);
        let tan_x = (hfov_deg.to_radians() / 2.0).tan();
        let tan_y = tan_x * f64::from(height) / f64::from(width);
        let (w, h) = (f64::from(width), f64::from(height));
        for j in 0..height {
            let v = (1.0 - 2.0 * (f64::from(j) + 0.5) / h) * tan_y;
            let row = forward + up * v;
            for i in 0..width {
                let u = (2.0 * (f64::from(i) + 0.5) / w - 1.0) * tan_x;
                let ray = row + right * u;
                out.put_pixel(i, j, image::Rgb(self.sample(&ray)));
            }
        }
        out
    }

    /// The four level views FlexVLN shows: front, right, back, left of `agent_heading`
    /// (radians), each `size`×`size` with a 90° field of view.
    pub fn four_views(&self, agent_heading: f64, size: u32) -> [RgbImage; 4] {
        std::array::from_fn(|k| self.render(agent_heading + k as f64 * FRAC_PI_2, 0.0, size, size, 90.0))
    }
}

fn dot(q: &Vector3<f64>, a: &[f64; 3]) -> f64 {
    q.x * a[0] + q.y * a[1] + q.z * a[2]
}

fn to_u8(x: f64) -> u8 {
    x.round().clamp(0.0, 255.0) as u8
}

/// PNG bytes of `img` (e.g. for a `data:image/png;base64,...` URL).
pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(img.as_raw(), img.width(), img.height(), image::ExtendedColorType::Rgb8)
        .expect("PNG encoding of an in-memory RGB image");
    buf
}

/// JPEG bytes of `img` at `quality` (clamped to 1–100).
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Vec<u8> {
    let mut buf = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, quality.clamp(1, 100))
        .encode_image(img)
        .expect("JPEG encoding of an in-memory RGB image");
    buf
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(a: &[f64; 3]) -> Vector3<f64> {
        Vector3::new(a[0], a[1], a[2])
    }

    #[test]
    fn face_table_is_orthonormal_and_not_mirrored() {
        for (i, [n, r, d]) in FACE_AXES.iter().enumerate() {
            let (n, r, d) = (v(n), v(r), v(d));
            assert!((r.cross(&d) - n).norm() < 1e-12, "face {i}: right x down != normal");
            assert!(n.dot(&r).abs() < 1e-12 && n.dot(&d).abs() < 1e-12 && r.dot(&d).abs() < 1e-12);
        }
        // Side faces: heading 0/90/180/270°, image down = world down.
        for (k, &[n, _, d]) in FACE_AXES.iter().enumerate().take(5).skip(1) {
            let want = direction((k - 1) as f64 * FRAC_PI_2, 0.0);
            assert!((v(&n) - want).norm() < 1e-12, "face {k} normal");
            assert_eq!(d, [0.0, 0.0, -1.0]);
        }
    }

    #[test]
    fn pose_yaw_of_canonical_pose() {
        // Face 1 along world +y: R = [[-1,0,0],[0,0,-1],[0,-1,0]], then yawed by Rz(psi).
        for deg in [0.0f64, 21.0, 90.0, 200.0] {
            let psi = -deg.to_radians();
            let (c, s) = (psi.cos(), psi.sin());
            let pose = [
                -c, 0.0, s, 1.0, -s, 0.0, -c, 2.0, 0.0, -1.0, 0.0, 3.0, 0.0, 0.0, 0.0, 1.0,
            ];
            let yaw = pose_yaw(&pose).unwrap();
            assert!(
                crate::env::geometry::wrap_pi(yaw - deg.to_radians()).abs() < 1e-9,
                "{deg}: {yaw}"
            );
        }
        assert_eq!(pose_yaw(&[0.0; 4]), None);
    }
}

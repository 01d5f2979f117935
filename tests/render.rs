//! Rendering views from skyboxes generated with known content (MP3D images are licensed and
//! absent). The face orientation is restated here independently of the library's table, in
//! `face_pixel_dir`, so the tests pin the documented convention.

use flexvln::agents::flexvln::perception::skybox::{encode_jpeg, encode_png, face_file_name, Skybox, SkyboxError};
use flexvln::env::geometry::direction;
use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use std::f64::consts::{FRAC_PI_2, PI};

const DEG: f64 = PI / 180.0;

/// The world direction (yaw offset 0) through the centre of pixel (`col`, `row`) of face `f`
/// (`n`×`n`), written out from the documented orientation: side faces seen from inside with
/// up = world up and columns clockwise; up/down faces as seen pitching up/down from heading 0.
fn face_pixel_dir(f: usize, col: u32, row: u32, n: u32) -> Vector3<f64> {
    let a = 2.0 * (f64::from(col) + 0.5) / f64::from(n) - 1.0; // -1 left .. +1 right
    let b = 2.0 * (f64::from(row) + 0.5) / f64::from(n) - 1.0; // -1 top .. +1 bottom
    match f {
        0 => Vector3::new(a, b, 1.0),    // up: right = +x, bottom edge borders face 1 (+y)
        1 => Vector3::new(a, 1.0, -b),   // heading 0 (+y): right = +x
        2 => Vector3::new(1.0, -a, -b),  // heading 90 (+x): left edge borders face 1
        3 => Vector3::new(-a, -1.0, -b), // heading 180 (-y)
        4 => Vector3::new(-1.0, a, -b),  // heading 270 (-x)
        5 => Vector3::new(a, -b, -1.0),  // down: top edge borders face 1
        _ => unreachable!(),
    }
}

/// A skybox whose every texel is `f(direction through it)`.
fn skybox_from_fn(n: u32, f: impl Fn(&Vector3<f64>) -> [u8; 3]) -> Skybox {
    let faces = std::array::from_fn(|k| RgbImage::from_fn(n, n, |c, r| Rgb(f(&face_pixel_dir(k, c, r, n)))));
    Skybox::from_faces(faces).unwrap()
}

/// A smooth, orientation-revealing colour: each channel follows one world axis.
fn smooth(d: &Vector3<f64>) -> [f64; 3] {
    let d = d.normalize();
    [128.0 + 110.0 * d.x, 128.0 + 110.0 * d.y, 128.0 + 110.0 * d.z]
}

fn smooth_u8(d: &Vector3<f64>) -> [u8; 3] {
    smooth(d).map(|x| x.round() as u8)
}

fn max_diff(a: [u8; 3], b: [u8; 3]) -> u8 {
    (0..3).map(|k| a[k].abs_diff(b[k])).max().unwrap()
}

const SOLID: [[u8; 3]; 6] = [
    [250, 250, 250],
    [200, 0, 0],
    [0, 200, 0],
    [0, 0, 200],
    [200, 200, 0],
    [10, 10, 10],
];

fn solid_skybox(n: u32) -> Skybox {
    Skybox::from_faces(std::array::from_fn(|k| RgbImage::from_pixel(n, n, Rgb(SOLID[k])))).unwrap()
}

fn centre(img: &RgbImage) -> [u8; 3] {
    img.get_pixel(img.width() / 2, img.height() / 2).0
}

#[test]
fn solid_faces_at_the_cardinal_views() {
    let sky = solid_skybox(16);
    for (k, face) in [1, 2, 3, 4].into_iter().enumerate() {
        let img = sky.render(k as f64 * FRAC_PI_2, 0.0, 64, 48, 90.0);
        assert_eq!(img.dimensions(), (64, 48));
        assert_eq!(centre(&img), SOLID[face], "heading {}°", k * 90);
    }
    assert_eq!(
        centre(&sky.render(0.3, FRAC_PI_2, 32, 32, 90.0)),
        SOLID[0],
        "straight up"
    );
    assert_eq!(
        centre(&sky.render(0.3, -FRAC_PI_2, 32, 32, 90.0)),
        SOLID[5],
        "straight down"
    );
    let views = sky.four_views(90.0 * DEG, 32);
    let want = [SOLID[2], SOLID[3], SOLID[4], SOLID[1]]; // front, right, back, left
    for (k, view) in views.iter().enumerate() {
        assert_eq!(view.dimensions(), (32, 32));
        assert_eq!(centre(view), want[k], "view {k} at agent heading 90°");
    }
    // The yaw offset puts face 1 at world heading 90°.
    let turned = sky.clone().with_yaw_offset(90.0 * DEG);
    assert_eq!(centre(&turned.four_views(90.0 * DEG, 16)[0]), SOLID[1]);
    assert_eq!(centre(&turned.render(0.0, 0.0, 16, 16, 90.0)), SOLID[4]);
}

/// Each face split into quadrants of distinct colours: face `f`, quadrant `q` (0 top-left,
/// 1 top-right, 2 bottom-left, 3 bottom-right).
fn quadrant_colour(f: usize, q: usize) -> [u8; 3] {
    [40 * f as u8 + 10, 60 * q as u8 + 20, 128]
}

#[test]
fn quadrants_pin_which_way_is_right_and_up() {
    let n = 32;
    let faces = std::array::from_fn(|f| {
        RgbImage::from_fn(n, n, |c, r| {
            Rgb(quadrant_colour(
                f,
                (usize::from(r >= n / 2) * 2) + usize::from(c >= n / 2),
            ))
        })
    });
    let sky = Skybox::from_faces(faces).unwrap();
    let (tl, tr, bl, br) = (0, 1, 2, 3);
    let mut cases = Vec::new();
    for f in 1..=4 {
        let h = (f - 1) as f64 * 90.0;
        // Right of the face centre is clockwise, up is up.
        cases.extend([
            (f, h + 20.0, 20.0, tr),
            (f, h - 20.0, 20.0, tl),
            (f, h + 20.0, -20.0, br),
            (f, h - 20.0, -20.0, bl),
        ]);
    }
    // Up face: its bottom half borders face 1 (heading 0), its right half face 2.
    cases.extend([
        (0, 30.0, 60.0, br),
        (0, -30.0, 60.0, bl),
        (0, 150.0, 60.0, tr),
        (0, 210.0, 60.0, tl),
    ]);
    // Down face: its top half borders face 1, its right half face 2.
    cases.extend([
        (5, 30.0, -60.0, tr),
        (5, -30.0, -60.0, tl),
        (5, 150.0, -60.0, br),
        (5, 210.0, -60.0, bl),
    ]);
    for (f, h, e, q) in cases {
        let got = sky.sample(&direction(h * DEG, e * DEG));
        assert_eq!(
            got,
            quadrant_colour(f, q),
            "heading {h}°, elevation {e}°: face {f} quadrant {q}"
        );
    }
    // Looking slightly right of heading 0 puts face 1's right half in the view's centre.
    assert_eq!(
        centre(&sky.render(20.0 * DEG, 10.0 * DEG, 16, 16, 60.0)),
        quadrant_colour(1, tr)
    );
    // Looking up and forward: the view's lower part is face 1's top, its upper part face 0's
    // bottom (the edge shared with face 1).
    let up_fwd = sky.render(0.0, 45.0 * DEG, 64, 64, 60.0);
    assert_eq!(up_fwd.get_pixel(20, 60).0, quadrant_colour(1, tl));
    assert_eq!(up_fwd.get_pixel(44, 60).0, quadrant_colour(1, tr));
    assert_eq!(up_fwd.get_pixel(20, 3).0, quadrant_colour(0, bl));
    assert_eq!(up_fwd.get_pixel(44, 3).0, quadrant_colour(0, br));
}

#[test]
fn face_aligned_views_reproduce_the_faces() {
    // A 90° square view looking at a face's centre sees exactly that face, texel for texel.
    let n = 24;
    let mut seed = 12345u32;
    let faces: [RgbImage; 6] = std::array::from_fn(|_| {
        RgbImage::from_fn(n, n, |_, _| {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let b = seed.to_le_bytes();
            Rgb([b[1], b[2], b[3]])
        })
    });
    let sky = Skybox::from_faces(faces.clone()).unwrap();
    let views = [
        (1, 0.0, 0.0),
        (2, 90.0, 0.0),
        (3, 180.0, 0.0),
        (4, 270.0, 0.0),
        (0, 0.0, 90.0),
        (5, 0.0, -90.0),
    ];
    for (f, h, e) in views {
        let img = sky.render(h * DEG, e * DEG, n, n, 90.0);
        for (c, r, p) in img.enumerate_pixels() {
            assert!(
                max_diff(p.0, faces[f].get_pixel(c, r).0) <= 1,
                "face {f} pixel ({c},{r})"
            );
        }
    }
}

#[test]
fn smooth_world_function_is_reproduced_everywhere() {
    let sky = skybox_from_fn(96, smooth_u8);
    // Continuity across all 12 cube edges: just either side of an edge.
    let axes: [Vector3<f64>; 6] = [
        Vector3::x(),
        -Vector3::x(),
        Vector3::y(),
        -Vector3::y(),
        Vector3::z(),
        -Vector3::z(),
    ];
    let mut edges = 0;
    for (i, a) in axes.iter().enumerate() {
        for b in &axes[i + 1..] {
            if a.dot(b).abs() > 0.5 {
                continue; // opposite faces share no edge
            }
            edges += 1;
            let along = a.cross(b);
            for t in [-0.7, 0.0, 0.7] {
                let on = a + b + along * t;
                let (pa, pb) = (sky.sample(&(on + (a - b) * 1e-3)), sky.sample(&(on - (a - b) * 1e-3)));
                assert!(max_diff(pa, pb) <= 3, "edge {a:?}/{b:?} at {t}: {pa:?} vs {pb:?}");
                assert!(max_diff(pa, smooth_u8(&on)) <= 3);
            }
        }
    }
    assert_eq!(edges, 12);
    // Every pixel of views at arbitrary headings/elevations shows f(ray).
    let (w, h) = (40u32, 30u32);
    let views = [
        (0.0, 0.0, 90.0),
        (17.0, 33.0, 90.0),
        (123.0, -41.0, 75.0),
        (200.0, 80.0, 90.0),
        (301.0, -85.0, 100.0),
        (359.0, 5.0, 60.0),
        (-45.0, 45.0, 90.0),
    ];
    let mut worst = 0;
    for (hd, ed, fov) in views {
        let img = sky.render(hd * DEG, ed * DEG, w, h, fov);
        let (head, elev) = (hd * DEG, ed * DEG);
        let fwd = direction(head, elev);
        let right = direction(head + FRAC_PI_2, 0.0);
        let up = direction(head, elev + FRAC_PI_2);
        let tx = (fov * DEG / 2.0).tan();
        let ty = tx * f64::from(h) / f64::from(w);
        for (c, r, p) in img.enumerate_pixels() {
            let u = (2.0 * (f64::from(c) + 0.5) / f64::from(w) - 1.0) * tx;
            let v = (1.0 - 2.0 * (f64::from(r) + 0.5) / f64::from(h)) * ty;
            let want = smooth_u8(&(fwd + right * u + up * v));
            let d = max_diff(p.0, want);
            worst = worst.max(d);
            assert!(
                d <= 3,
                "view h={hd} e={ed} fov={fov} pixel ({c},{r}): {:?} vs {want:?}",
                p.0
            );
        }
    }
    eprintln!("worst channel error {worst}");
    // four_views: front/right/back/left centres face the agent's heading + 0/90/180/270°.
    for (k, view) in sky.four_views(30.0 * DEG, 32).iter().enumerate() {
        let want = smooth_u8(&direction((30.0 + 90.0 * k as f64) * DEG, 0.0));
        let got = view.get_pixel(16, 16).0; // just right of/below the centre
        assert!(max_diff(got, want) <= 6, "view {k}: {got:?} vs {want:?}");
    }
}

#[test]
fn yaw_offset_rotates_the_skybox_about_z() {
    // The skybox of f(d) turned by yaw reproduces f(Rz(yaw)·d) at world direction d.
    let sky = skybox_from_fn(64, smooth_u8).with_yaw_offset(70.0 * DEG);
    for (h, e) in [(0.0, 0.0), (70.0, 10.0), (160.0, -30.0), (300.0, 50.0)] {
        let got = sky.sample(&direction(h * DEG, e * DEG));
        let want = smooth_u8(&direction((h - 70.0) * DEG, e * DEG));
        assert!(max_diff(got, want) <= 3, "h={h} e={e}: {got:?} vs {want:?}");
    }
}

#[test]
fn load_round_trip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let vp = "0f37bd0737e349de9d536263a4bdd60d";
    let n = 64;
    let faces: [RgbImage; 6] =
        std::array::from_fn(|k| RgbImage::from_fn(n, n, |c, r| Rgb(smooth_u8(&face_pixel_dir(k, c, r, n)))));
    for (k, face) in faces.iter().enumerate() {
        std::fs::write(dir.path().join(face_file_name(vp, k)), encode_jpeg(face, 95)).unwrap();
    }
    let loaded = Skybox::load(dir.path(), vp).unwrap();
    let direct = Skybox::from_faces(faces.clone()).unwrap();
    assert_eq!(loaded.face_size(), n);
    let (a, b) = (
        loaded.render(0.4, 0.2, 48, 36, 90.0),
        direct.render(0.4, 0.2, 48, 36, 90.0),
    );
    let total: u64 = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| u64::from(x.abs_diff(*y)))
        .sum();
    let worst = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap();
    let mean = total as f64 / a.as_raw().len() as f64;
    assert!(mean <= 2.0 && worst <= 12, "JPEG error: mean {mean}, max {worst}");

    // A missing face is an error naming the file.
    let missing = dir.path().join(face_file_name(vp, 3));
    std::fs::remove_file(&missing).unwrap();
    let err = Skybox::load(dir.path(), vp).unwrap_err();
    assert!(matches!(err, SkyboxError::Missing { .. }), "{err:?}");
    assert!(err.to_string().contains(&format!("{vp}_skybox3_sami.jpg")), "{err}");

    // A corrupt face too.
    std::fs::write(&missing, b"not a jpeg").unwrap();
    let err = Skybox::load(dir.path(), vp).unwrap_err();
    assert!(matches!(err, SkyboxError::Decode { .. }), "{err:?}");
    assert!(err.to_string().contains("_skybox3_sami.jpg"), "{err}");

    // A face of the wrong size names its file.
    std::fs::write(&missing, encode_jpeg(&RgbImage::new(32, 32), 90)).unwrap();
    let err = Skybox::load(dir.path(), vp).unwrap_err();
    assert!(err.to_string().contains("_skybox3_sami.jpg"), "{err}");
}

#[test]
fn from_faces_rejects_bad_sizes() {
    let mut faces: [RgbImage; 6] = std::array::from_fn(|_| RgbImage::new(8, 8));
    faces[2] = RgbImage::new(8, 9);
    assert!(matches!(
        Skybox::from_faces(faces.clone()),
        Err(SkyboxError::NotSquare { face: 2, .. })
    ));
    faces[2] = RgbImage::new(4, 4);
    assert!(matches!(
        Skybox::from_faces(faces.clone()),
        Err(SkyboxError::SizeMismatch {
            face: 2,
            size: 4,
            expected: 8
        })
    ));
    let empty: [RgbImage; 6] = std::array::from_fn(|_| RgbImage::new(0, 0));
    assert!(matches!(Skybox::from_faces(empty), Err(SkyboxError::Empty)));
}

#[test]
fn encoders_round_trip() {
    let img = RgbImage::from_fn(20, 10, |c, r| Rgb([c as u8 * 10, r as u8 * 20, 77]));
    let png = encode_png(&img);
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let back = image::load_from_memory(&png).unwrap().into_rgb8();
    assert_eq!(back, img);
    let jpg = encode_jpeg(&img, 90);
    assert_eq!(&jpg[..2], b"\xff\xd8");
    let back = image::load_from_memory(&jpg).unwrap().into_rgb8();
    assert_eq!(back.dimensions(), (20, 10));
}

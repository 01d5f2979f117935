//! The environment: graphs, shortest paths, geometry and action phrases.

use std::f64::consts::PI;
use std::sync::Arc;

use flexvln::env::geometry::{self, Sector};
use flexvln::env::{describe_move, GraphError, GraphStore, MoveDirection, NavGraph};

use crate::support::{toy_scan, vp, write_graph};

#[test]
fn graph_follows_the_official_edge_rule() {
    let dir = tempfile::tempdir().unwrap();
    let path = toy_scan(dir.path());
    let g = NavGraph::load("toy", &path).unwrap();
    // x is excluded: not a node, and its edges are dropped.
    assert_eq!(g.len(), 5);
    assert!(!g.contains("x"));
    assert_eq!(g.edge_count(), 4);
    let [a, b, c, d, e] = ["a", "b", "c", "d", "e"].map(|v| g.ix(v).unwrap());
    // Edges were written on one side only; the graph is undirected.
    assert!(g.is_neighbour(b, a) && g.is_neighbour(a, b));
    assert!(!g.is_neighbour(a, d));
    assert_eq!(g.neighbours(e).len(), 0);
    // Euclidean weights, shortest distances.
    assert_eq!(g.distance(a, b), 3.0);
    assert_eq!(g.distance(a, c), 5.0, "direct edge a-c (5) beats a-b-c (7)");
    assert!((g.distance(a, d) - (5.0 + 2f64.sqrt())).abs() < 1e-12);
    assert_eq!(g.distance(d, a), g.distance(a, d));
    assert_eq!(g.distance(a, a), 0.0);
    assert!(g.distance(a, e).is_infinite());
    assert_eq!(g.shortest_path(a, d).unwrap(), vec![a, c, d]);
    assert_eq!(g.shortest_path(b, b).unwrap(), vec![b]);
    assert!(g.shortest_path(a, e).is_none());
    assert_eq!(g.path_length(&[a, b, c]), 7.0);
    assert!(matches!(g.require("zz"), Err(GraphError::UnknownViewpoint { .. })));
}

#[test]
fn floors_and_geometry_follow_the_simulator_conventions() {
    let dir = tempfile::tempdir().unwrap();
    let mut hi = vp("up", 0.0, 1.0, 3.4);
    hi.height = 1.4; // floor at 2.0 m: the storey above
    let path = write_graph(
        dir.path(),
        "s",
        &[vp("o", 0.0, 0.0, 1.5), hi, vp("east", 1.0, 0.0, 1.5)],
        &[("o", "up"), ("o", "east")],
    );
    let g = NavGraph::load("s", &path).unwrap();
    let (o, up, east) = (g.ix("o").unwrap(), g.ix("up").unwrap(), g.ix("east").unwrap());
    assert_eq!(g.floor(o), 0);
    assert_eq!(g.floor(up), 1);
    assert_eq!(g.height_above_floor(up), 1.4);
    // Heading from +y, clockwise: +y is 0, +x is 90 degrees.
    assert!((g.heading(o, up) - 0.0).abs() < 1e-12);
    assert!((g.heading(o, east) - PI / 2.0).abs() < 1e-12);
    assert!((g.heading(east, o) - 3.0 * PI / 2.0).abs() < 1e-12);
    assert!(g.elevation(o, up) > 1.0, "the stairs go up steeply");
    assert!((g.height_change(o, up) - 1.9).abs() < 1e-12);
    assert_eq!(
        describe_move(
            geometry::relative_heading(0.0, g.heading(o, up)),
            g.height_change(o, up)
        ),
        MoveDirection::GoUpstairs
    );
}

#[test]
fn geometry_helpers_wrap_and_index_views() {
    assert!((geometry::relative_heading(350f64.to_radians(), 10f64.to_radians()) - 20f64.to_radians()).abs() < 1e-12);
    assert!((geometry::relative_heading(10f64.to_radians(), 350f64.to_radians()) + 20f64.to_radians()).abs() < 1e-12);
    assert_eq!(geometry::wrap_pi(PI), PI);
    assert_eq!(geometry::wrap_pi(-PI), PI);
    // View indices: 12-23 level, heading multiples of 30 degrees.
    assert_eq!(geometry::view_index(0.0, 0.0), 12);
    assert_eq!(geometry::view_index(90f64.to_radians(), 0.0), 15);
    assert_eq!(geometry::view_index(359f64.to_radians(), 0.0), 12);
    assert_eq!(geometry::view_index(0.0, -30f64.to_radians()), 0);
    assert_eq!(geometry::view_index(60f64.to_radians(), 30f64.to_radians()), 26);
    for ix in 0..36u8 {
        assert_eq!(
            geometry::view_index(geometry::view_heading(ix), geometry::view_elevation(ix)),
            ix
        );
    }
    let v = geometry::direction(1.0, 0.3);
    assert!((geometry::heading_of(&v) - 1.0).abs() < 1e-12 && (geometry::elevation_of(&v) - 0.3).abs() < 1e-12);
    // Sectors relative to the agent's heading (facing 90 degrees = +x).
    let h = PI / 2.0;
    assert_eq!(Sector::of_view(h, 15), Sector::Front); // view at 90
    assert_eq!(Sector::of_view(h, 18), Sector::Right); // 180
    assert_eq!(Sector::of_view(h, 21), Sector::Back); // 270
    assert_eq!(Sector::of_view(h, 12), Sector::Left); // 0
    assert_eq!(Sector::of(0.0, 44f64.to_radians()), Sector::Front);
    assert_eq!(Sector::of(0.0, 45f64.to_radians()), Sector::Right);
    assert_eq!(Sector::of(0.0, -46f64.to_radians()), Sector::Left);
}

#[test]
fn action_phrases_follow_the_paper_thresholds() {
    let d = |deg: f64, dz: f64| describe_move(deg.to_radians(), dz);
    assert_eq!(d(0.0, 0.0), MoveDirection::GoForward);
    assert_eq!(d(29.9, 0.0), MoveDirection::GoForward);
    assert_eq!(d(-29.9, 0.1), MoveDirection::GoForward);
    assert_eq!(d(30.0, 0.0), MoveDirection::TurnRight);
    assert_eq!(d(150.0, 0.0), MoveDirection::TurnRight);
    assert_eq!(d(-90.0, 0.0), MoveDirection::TurnLeft);
    assert_eq!(d(150.1, 0.0), MoveDirection::TurnAround);
    assert_eq!(d(-170.0, 0.0), MoveDirection::TurnAround);
    assert_eq!(
        d(340.0, 0.0),
        MoveDirection::GoForward,
        "turns are wrapped to (-180, 180]"
    );
    assert_eq!(d(330.0, 0.0), MoveDirection::TurnLeft);
    assert_eq!(d(90.0, 0.2), MoveDirection::TurnRight, "0.2 m exactly is not stairs");
    assert_eq!(d(90.0, 0.21), MoveDirection::GoUpstairs);
    assert_eq!(d(0.0, -0.5), MoveDirection::GoDownstairs);
    assert_eq!(
        MoveDirection::TurnLeft.action_text("the sofa", "a living room"),
        "turn left to the sofa, facing toward a living room"
    );
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn malformed_graph_files_name_file_record_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad_connectivity.json");
    let cases: &[(&str, &[&str])] = &[
        ("[{\"image_id\": \"a\", \"included\": true, \"unobstructed\": [false]}]", &["record 0", "`pose`", "missing"]),
        (
            "[{\"image_id\": \"a\", \"pose\": [1,2,3], \"included\": true, \"unobstructed\": [false]}]",
            &["record 0", "`pose`", "16 numbers"],
        ),
        (
            "[{\"image_id\": \"a\", \"pose\": [0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0], \"included\": \"yes\", \"unobstructed\": [false]}]",
            &["record 0", "`included`", "a boolean"],
        ),
        (
            "[{\"image_id\": \"a\", \"pose\": [0,0,0,0,0,0,0,0,0,0,0,0,0,0,0,0], \"included\": true, \"unobstructed\": [false, true]}]",
            &["record 0", "`unobstructed`", "1 booleans"],
        ),
        ("{\"not\": \"a list\"}", &["a JSON list"]),
        ("[{\"image_id\": ", &["not valid JSON", "line 1"]),
    ];
    for (text, wants) in cases {
        std::fs::write(&p, text).unwrap();
        let err = NavGraph::load("bad", &p).unwrap_err().to_string();
        assert!(err.contains("bad_connectivity.json"), "{err}");
        for w in *wants {
            assert!(err.contains(w), "`{err}` should contain `{w}`");
        }
    }
    let err = NavGraph::load("bad", &dir.path().join("absent.json"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("absent.json") && err.contains("cannot read"), "{err}");
}

#[test]
fn graph_store_loads_lazily_once_and_reports_unknown_scans() {
    let dir = tempfile::tempdir().unwrap();
    toy_scan(dir.path());
    std::fs::write(dir.path().join("connectivity/broken_connectivity.json"), "[").unwrap();
    let store = Arc::new(GraphStore::open(&dir.path().join("connectivity")).unwrap());
    assert_eq!(store.scans().collect::<Vec<_>>(), vec!["broken", "toy"]);
    // Many threads ask at once; all get the same graph.
    let graphs: Vec<_> = (0..8)
        .map(|_| {
            let s = store.clone();
            std::thread::spawn(move || s.get("toy").unwrap())
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|h| h.join().unwrap())
        .collect();
    assert!(graphs.windows(2).all(|w| Arc::ptr_eq(&w[0], &w[1])));
    let err = store.get("nope").unwrap_err().to_string();
    assert!(err.contains("nope") && err.contains("nope_connectivity.json"), "{err}");
    // A broken file fails, and keeps failing with the same message.
    let e1 = store.get("broken").unwrap_err().to_string();
    assert!(e1.contains("broken_connectivity.json"), "{e1}");
    assert_eq!(store.get("broken").unwrap_err().to_string(), e1);
    assert!(store.preload(None, 2).is_err());
    assert!(store.preload(Some(&["toy"]), 2).is_ok());
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn real_graphs_load_and_are_symmetric() {
    let data = crate::support::shared_data();
    let store = GraphStore::open(&data.join("connectivity")).unwrap();
    assert_eq!(store.scans().count(), 90);
    let g = store.get("zsNo4HB9uLZ").unwrap();
    assert!(g.len() > 50);
    for a in 0..g.len() as u32 {
        for &(b, w) in g.neighbours(a) {
            assert!(g.is_neighbour(b, a));
            assert!((g.distance(a, b) - w).abs() < 1e-9 || g.distance(a, b) < w);
        }
    }
}

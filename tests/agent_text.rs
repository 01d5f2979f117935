//! The FlexVLN text layer: prompts, observations, move descriptions and the strict parsers.

use std::f64::consts::PI;

use flexvln::agents::flexvln::describe::{self, Surroundings};
use flexvln::agents::flexvln::followers::TextKind;
use flexvln::agents::flexvln::perception::annotations::{self as observation, dominant_sector};
use flexvln::agents::flexvln::planner::{self, PlanError, PlannerOutput};
use flexvln::agents::flexvln::{followers::arbiter, locator, verifier};
use flexvln::benchmark::objects::ObjectAnnotation;
use flexvln::env::geometry::Sector;
use flexvln::env::{MoveDirection, NavGraph};
use flexvln::prompts::{render, PromptError, PromptSet};
use rand::SeedableRng;

use crate::support::toy_scan;

#[test]
fn prompts_load_hash_and_render_strictly() {
    let set = PromptSet::load(&PromptSet::default_dir()).unwrap();
    let principle = [
        "role",
        "objective",
        "input_definitions",
        "output_requirements",
        "abilities",
        "constraints",
    ]
    .map(|p| format!("planner/{p}"));
    let names: Vec<&str> = principle.iter().map(String::as_str).collect();
    let system = set.join(&names).unwrap();
    assert!(system.contains("Agent2") && system.contains("Finished!") && system.contains("go out of"));
    assert_eq!(
        set.hashes().len(),
        set.hashes().values().collect::<std::collections::BTreeSet<_>>().len(),
        "distinct files, distinct hashes"
    );
    let h1 = set.hash_of(&names).unwrap();
    assert_eq!(h1.len(), 64);
    assert_ne!(h1, set.hash_of(&names[..5]).unwrap());
    let user = set
        .render(
            "planner/user",
            &[
                ("instruction", "Find the vase"),
                ("history", "(none)"),
                ("observation", "Height off ground is 0.0 meters."),
                ("feedback", ""),
            ],
        )
        .unwrap();
    assert!(user.starts_with("Instruction: Find the vase"));
    assert_eq!(
        set.render("planner/user", &[("instruction", "x")]).unwrap_err(),
        PromptError::Unfilled {
            name: "planner/user".into(),
            placeholder: "history".into(),
            given: "instruction".into()
        }
    );
    assert!(matches!(
        render("t", "{a}", &[("a", "1"), ("b", "2")]),
        Err(PromptError::Unused { .. })
    ));
    assert_eq!(
        render("t", "{{literal}} {a} {not a placeholder", &[("a", "1")]).unwrap(),
        "{literal} 1 {not a placeholder"
    );
    assert!(matches!(set.get("planner/nope"), Err(PromptError::Missing { .. })));
    // Editing a file changes its hash.
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("p")).unwrap();
    std::fs::write(dir.path().join("p/a.txt"), "one").unwrap();
    let a = PromptSet::load(dir.path()).unwrap().hashes();
    std::fs::write(dir.path().join("p/a.txt"), "two").unwrap();
    assert_ne!(a, PromptSet::load(dir.path()).unwrap().hashes());
}

fn obj(id: &str, name: &str, views: &[u8]) -> ObjectAnnotation {
    ObjectAnnotation {
        obj_id: id.into(),
        name: name.into(),
        visible_pos: views.to_vec(),
    }
}

#[test]
fn observations_group_annotated_objects_into_the_four_views() {
    // Facing heading 0: views 12 (0°) front, 15 (90°) right, 18 (180°) back, 21 (270°) left.
    assert_eq!(dominant_sector(0.0, &[15, 16, 27]), Some(Sector::Right));
    assert_eq!(
        dominant_sector(0.0, &[11, 12, 13]),
        Some(Sector::Front),
        "views at 330, 0 and 30 degrees"
    );
    assert_eq!(
        dominant_sector(PI, &[12]),
        Some(Sector::Back),
        "turning around puts the same view behind"
    );
    assert_eq!(dominant_sector(0.0, &[]), None);
    let dir = tempfile::tempdir().unwrap();
    let g = NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let objects = [
        obj("1", "sofa", &[12, 13]),
        obj("2", "lamp", &[15]),
        obj("3", "sofa", &[0]),
        obj("4", "door", &[21, 9]),
    ];
    let o = observation::from_annotations(&g, g.ix("a").unwrap(), 0.0, &objects, Some("a living room".into()));
    assert_eq!(
        o.text(),
        "Height off ground is 0.0 meters. A living room. Front: Objects in 3m: sofa. Right: Objects in 3m: lamp. \
         Back: Objects in 3m: none. Left: Objects in 3m: door."
    );
    assert_eq!(o.view_text(Sector::Right), "Right: Objects in 3m: lamp.");
    // d's floor is 1 m above the lowest floor of the toy scan.
    let up = observation::from_annotations(&g, g.ix("d").unwrap(), 0.0, &[], None);
    assert!(
        up.text().starts_with("Height off ground is 1.0 meters. Front:"),
        "{}",
        up.text()
    );
}

#[test]
fn scenes_name_the_rooms_of_the_house_regions_here_and_ahead() {
    use flexvln::agents::flexvln::followers::world::RegionIndex;
    use flexvln::agents::flexvln::perception::scenes::{room_of, Scenes};
    use flexvln::benchmark::objects::ObjectIndex;
    use std::collections::HashMap;
    use std::sync::Arc;

    // The rule: the first room whose defining objects occur, else a hallway.
    assert_eq!(room_of(["bed", "toilet", "sofa"]), "a bathroom");
    assert_eq!(room_of(["sofa", "bed"]), "a bedroom");
    assert_eq!(room_of(["lamp", "kitchen cabinet"]), "a kitchen");
    assert_eq!(room_of(["sofa", "lamp"]), "a living room");
    assert_eq!(room_of(["lamp", "picture"]), "a hallway");
    assert_eq!(room_of([]), "a hallway");

    let dir = tempfile::tempdir().unwrap();
    let g = Arc::new(NavGraph::load("toy", &toy_scan(dir.path())).unwrap());
    crate::support::toy_regions(dir.path());
    let bboxes = dir.path().join("BBoxes.json");
    std::fs::write(
        &bboxes,
        r#"{"toy_b": {"1": {"name": "bed", "visible_pos": [15], "bbox2d": []}},
            "toy_c": {"2": {"name": "sofa", "visible_pos": [12], "bbox2d": []}},
            "toy_d": {"3": {"name": "toilet", "visible_pos": [], "bbox2d": []}}}"#,
    )
    .unwrap();
    let objects = ObjectIndex::load(&bboxes).unwrap();
    let regions = RegionIndex::load(&flexvln::datadir::DataRoot::at(dir.path())).unwrap();
    let graphs = HashMap::from([("toy".to_string(), g.clone())]);
    let scenes = Scenes::build(&graphs, &objects, &regions);
    let ix = |v: &str| g.ix(v).unwrap();
    // a shares region 0 with b and its bed; c's region has the sofa; d is a region of its own
    // whose only object is not visible.
    assert_eq!(scenes.room(&g, ix("a")), "a bedroom");
    assert_eq!(scenes.room(&g, ix("c")), "a living room");
    assert_eq!(scenes.room(&g, ix("d")), "a hallway");
    // At a facing north: c (37°) is ahead in another region, b (90°) to the right in the same.
    assert_eq!(
        scenes.view(&g, ix("a"), 0.0, Sector::Front),
        "a bedroom, a living room ahead"
    );
    assert_eq!(scenes.view(&g, ix("a"), 0.0, Sector::Right), "a bedroom");
    assert_eq!(scenes.view(&g, ix("a"), 0.0, Sector::Back), "a bedroom");
    // At c: d ahead; behind, b (4 m) is nearer than a (5 m).
    assert_eq!(
        scenes.view(&g, ix("c"), 0.0, Sector::Front),
        "a living room, a hallway ahead"
    );
    assert_eq!(
        scenes.view(&g, ix("c"), 0.0, Sector::Back),
        "a living room, a bedroom ahead"
    );
    assert_eq!(
        scenes.view(&g, ix("c"), PI, Sector::Front),
        "a living room, a bedroom ahead",
        "turning around puts b ahead"
    );
    // In the observation text: `{Orientation}: {Scene description}. Objects in 3m: …`.
    let mut o = observation::from_annotations(&g, ix("a"), 0.0, objects.objects_at("toy", "a"), None);
    for v in &mut o.views {
        v.scene = Some(scenes.view(&g, ix("a"), 0.0, v.sector));
    }
    assert_eq!(
        o.view_text(Sector::Front),
        "Front: a bedroom, a living room ahead. Objects in 3m: none."
    );
    // The moves' `facing toward {scene}` is the next viewpoint's Front scene on arrival.
    let sofa = vec!["sofa".to_string()];
    let scene = scenes.view(&g, ix("c"), g.heading(ix("a"), ix("c")), Sector::Front);
    let m = describe::describe(
        &g,
        ix("a"),
        ix("c"),
        0.0,
        &Surroundings {
            objects: &sofa,
            scene: Some(&scene),
        },
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
    );
    assert_eq!(
        m.text,
        "Turn right to the sofa, facing toward a living room, a hallway ahead"
    );
}

#[test]
fn moves_are_described_with_the_papers_phrases() {
    let dir = tempfile::tempdir().unwrap();
    let g = NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let ix = |v: &str| g.ix(v).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let lamp = vec!["lamp".to_string()];
    let m = describe::describe(
        &g,
        ix("a"),
        ix("b"),
        0.0,
        &Surroundings {
            objects: &lamp,
            scene: Some("a kitchen"),
        },
        &mut rng,
    );
    assert_eq!(m.direction, MoveDirection::TurnRight);
    assert_eq!(m.text, "Turn right to the lamp, facing toward a kitchen");
    assert_eq!(describe::symbolic(&m), "Turn 90 degrees. Move 3.0 meters.");
    let m = describe::describe(
        &g,
        ix("b"),
        ix("c"),
        PI / 2.0,
        &Surroundings {
            objects: &[],
            scene: None,
        },
        &mut rng,
    );
    assert_eq!(m.text, "Turn left to the next spot, facing toward the open area");
    let up = describe::describe(
        &g,
        ix("c"),
        ix("d"),
        0.0,
        &Surroundings {
            objects: &lamp,
            scene: None,
        },
        &mut rng,
    );
    assert_eq!(up.text, "Go upstairs");
    // The object choice is a seeded draw among those at the next viewpoint.
    let many: Vec<String> = ["chair", "table", "plant"].map(String::from).to_vec();
    let pick = |seed| {
        describe::describe(
            &g,
            ix("a"),
            ix("c"),
            0.6,
            &Surroundings {
                objects: &many,
                scene: None,
            },
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        )
        .text
    };
    assert_eq!(pick(5), pick(5));
    assert!(pick(5).starts_with("Go forward to the "), "{}", pick(5));
    assert!(pick(5).ends_with(", facing toward the area with the chair and the table"));
}

#[test]
fn the_planner_prompt_describes_the_variant_that_runs() {
    use flexvln::agents::flexvln::planner::{system_prompt, HistoryMode, PlannerConfig};
    let set = PromptSet::load(&PromptSet::default_dir()).unwrap();
    let prompt = |history, include_guidances, action_space, structured| {
        let cfg = PlannerConfig {
            history,
            include_guidances,
            action_space,
            ..Default::default()
        };
        let (system, names) = system_prompt(&cfg, &set, structured).unwrap();
        let names: Vec<&str> = names.iter().map(String::as_str).collect();
        (system, set.hash_of(&names).unwrap())
    };
    let phrases = "go downstairs, go upstairs, go forward, go through, go past, turn around";
    let (paper, paper_hash) = prompt(HistoryMode::Trajectory2, false, true, false);
    assert!(
        paper.contains("facing toward {scene}") && !paper.contains("{history}"),
        "{paper}"
    );
    assert!(paper.contains(phrases) && paper.contains("Use only the action phrases listed."));
    assert!(!paper.contains("Guidance {n}"));
    // "w/o action space" (Table IV iv): neither the output requirements nor the constraints
    // list or mention the action phrases, in free text and in JSON.
    for structured in [false, true] {
        let (free, free_hash) = prompt(HistoryMode::Trajectory2, false, false, structured);
        assert!(
            !free.contains("go downstairs") && !free.contains("action phrase"),
            "{free}"
        );
        assert!(free.contains("Guidance") && free.contains("Finished"));
        assert_ne!(free_hash, paper_hash);
    }
    let (_, json_hash) = prompt(HistoryMode::Trajectory2, false, true, true);
    // Each history variant describes its own format.
    let (t1, t1_hash) = prompt(HistoryMode::Trajectory1, false, true, false);
    assert!(
        t1.contains("Turn {angle} degrees. Move {distance} meters.") && !t1.contains("facing toward"),
        "{t1}"
    );
    let (none, none_hash) = prompt(HistoryMode::None, false, true, false);
    assert!(
        none.contains("moves are not listed") && !none.contains("facing toward") && !none.contains("Turn {angle}"),
        "{none}"
    );
    let (with_g, with_g_hash) = prompt(HistoryMode::None, true, true, false);
    assert!(with_g.contains("moves are not listed") && with_g.contains("\"Guidance {n}: {guidance}\""));
    let (t2g, t2g_hash) = prompt(HistoryMode::Trajectory2, true, true, false);
    assert!(t2g.contains("facing toward {scene}") && t2g.contains("Guidance {n}"));
    let hashes: std::collections::BTreeSet<_> =
        [&paper_hash, &json_hash, &t1_hash, &none_hash, &with_g_hash, &t2g_hash].into();
    assert_eq!(hashes.len(), 6, "every variant has its own prompt hash");
    // The history the planner then gets reads as its definition says.
    assert_eq!(planner::history(HistoryMode::None, false, &[], &[]), "(none)");
    assert_eq!(
        planner::history(HistoryMode::None, true, &[], &["Go forward.".into()]),
        "Guidance 1: Go forward."
    );
}

#[test]
fn equally_similar_objects_go_to_the_most_visible_or_the_first_in_the_file() {
    use flexvln::agents::flexvln::locator::{choose, TieBreak};
    let objects = [
        obj("1", "chair", &[12]),
        obj("2", "table", &[12, 13, 14, 15]),
        obj("3", "chair", &[12, 13, 14]),
        obj("4", "chair", &[1, 2, 3]),
    ];
    // Ranked best first; the three chairs have the same similarity (the same name).
    let ranked = [(0, 0.9), (2, 0.9), (3, 0.9), (1, 0.4)];
    assert_eq!(
        choose(&objects, &ranked, TieBreak::MostViews),
        2,
        "chair 3: three views, first in the file"
    );
    assert_eq!(choose(&objects, &ranked, TieBreak::FileOrder), 0);
    // No tie: the best wins whatever the rule.
    let ranked = [(1, 0.95), (2, 0.9)];
    assert_eq!(choose(&objects, &ranked, TieBreak::MostViews), 1);
    assert_eq!(choose(&objects, &ranked, TieBreak::FileOrder), 1);
    assert_eq!(choose(&objects, &[], TieBreak::MostViews), 0);
}

#[test]
fn the_planner_parser_is_strict() {
    let ok = "Thought: The kitchen is probably to the left.\nDirection: Left\nGuidance: Turn left, go through the doorway and stop next to the sofa.";
    match planner::parse(ok, true).unwrap() {
        PlannerOutput::Step {
            thought,
            direction,
            guidance,
        } => {
            assert_eq!(thought, "The kitchen is probably to the left.");
            assert_eq!(direction, Sector::Left);
            assert_eq!(guidance, "Turn left, go through the doorway and stop next to the sofa.");
        }
        other => panic!("{other:?}"),
    }
    let bold = "**Thought:** I have explored the hall\nand the stairs.\n**Direction:** Front\n**Guidance:** Go past the table and chairs, then turn right at the fridge.";
    match planner::parse(bold, true).unwrap() {
        PlannerOutput::Step { thought, direction, .. } => {
            assert_eq!(thought, "I have explored the hall and the stairs.");
            assert_eq!(direction, Sector::Front);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        planner::parse("Thought: the vase is here.\nFinished!", true).unwrap(),
        PlannerOutput::Finished {
            thought: Some("the vase is here.".into())
        }
    );
    assert_eq!(
        planner::parse("Finished!", true).unwrap(),
        PlannerOutput::Finished { thought: None }
    );
    assert_eq!(
        planner::parse("Thought: t\nDirection: Up\nGuidance: go upstairs", true).unwrap_err(),
        PlanError::Direction("Up".into())
    );
    assert_eq!(
        planner::parse("Thought: t\nDirection: Left", true).unwrap_err(),
        PlanError::Missing("Guidance")
    );
    assert_eq!(
        planner::parse("I would go left", true).unwrap_err(),
        PlanError::Missing("Direction")
    );
    let walk = "Thought: t\nDirection: Back\nGuidance: Go to the kitchen and walk to the fridge.";
    match planner::parse(walk, true).unwrap_err() {
        PlanError::OutsideActionSpace { clause } => assert_eq!(clause, "walk to the fridge"),
        e => panic!("{e:?}"),
    }
    assert!(
        planner::parse(walk, false).is_ok(),
        "the w/o-action-space ablation accepts any verb"
    );
    assert!(planner::check_action_space("Go out of the bedroom, turn left at the lamp then go downstairs.").is_ok());
    assert!(planner::check_action_space("Stop.").is_ok());
    assert!(
        planner::check_action_space("Go forwardly").is_err(),
        "phrases match whole words"
    );
    assert!(planner::check_action_space("Open the door").is_err());
    assert_eq!(
        planner::clauses("go past the sofa, chairs and table, then stop"),
        vec!["go past the sofa chairs and table", "stop"]
    );
}

#[test]
fn verdicts_choices_and_targets_parse() {
    assert_eq!(
        verifier::parse("Feasible: Yes\nReason: the hallway is open.").unwrap(),
        verifier::Verdict {
            feasible: true,
            reason: "the hallway is open.".into()
        }
    );
    assert!(
        !verifier::parse("**Feasible:** No\n**Reason:** a closed door blocks it")
            .unwrap()
            .feasible
    );
    assert!(
        !verifier::parse(r#"{"feasible": false, "reason": "wall"}"#)
            .unwrap()
            .feasible
    );
    assert!(verifier::parse("Feasible: maybe").is_err());
    assert!(verifier::parse("It looks fine").is_err());

    let dir = tempfile::tempdir().unwrap();
    let g = NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let none = Surroundings {
        objects: &[],
        scene: None,
    };
    let a = g.ix("a").unwrap();
    let cands: Vec<_> = g
        .neighbours(a)
        .iter()
        .map(|&(n, _)| describe::describe(&g, a, n, 0.6, &none, &mut rng))
        .collect();
    assert_ne!(cands[0].text, cands[1].text);
    let opts = arbiter::options(&cands);
    assert!(opts.starts_with("(A) ") && opts.contains("\n(B) "), "{opts}");
    for (reply, want) in [
        ("B", 1),
        ("(A)", 0),
        ("b.", 1),
        ("Answer: B", 1),
        ("**A**", 0),
        ("Option B", 1),
    ] {
        assert_eq!(arbiter::parse(reply, &cands).unwrap(), want, "{reply}");
    }
    assert_eq!(
        arbiter::parse(&format!("I pick: {}", cands[1].text), &cands).unwrap(),
        1
    );
    assert!(arbiter::parse("C", &cands).is_err(), "only two options");
    assert!(arbiter::parse("none of them", &cands).is_err());

    assert_eq!(locator::parse("Target: the white vase").unwrap(), "the white vase");
    assert_eq!(locator::parse("**Target:** \"coffee table\".").unwrap(), "coffee table");
    assert!(locator::parse("the vase").is_err());
}

#[test]
fn followers_propose_and_the_ensemble_agrees_or_asks_the_arbiter() {
    use flexvln::agents::flexvln::followers::{
        clause_direction, decide, summed, Choice, Decision, Follower, FollowerInput, KeywordFollower, Proposal,
    };
    let p = |logits: &[f64], stop: f64| Proposal {
        candidates: vec![10, 11, 12][..logits.len()].to_vec(),
        logits: logits.to_vec(),
        stop,
    };
    assert_eq!(p(&[1.0, 3.0], 0.0).argmax(), Choice::Move(11));
    assert_eq!(p(&[1.0, 1.0], 1.0).argmax(), Choice::Stop, "ties go to stop");
    assert_eq!(
        decide(&[p(&[1.0, 3.0], 0.0), p(&[0.0, 2.0], 1.0), p(&[0.0, 5.0], 1.0)]),
        Decision::Agreed(Choice::Move(11))
    );
    assert_eq!(
        decide(&[p(&[3.0, 1.0], 0.0), p(&[0.0, 2.0], 1.0), p(&[4.0, 0.0], 1.0)]),
        Decision::Arbitrate(vec![Choice::Move(10), Choice::Move(11)])
    );
    // Summed logits: 3+0+4 = 7 for 10, 1+2+0 = 3 for 11, stop 2.
    assert_eq!(
        summed(&[p(&[3.0, 1.0], 0.0), p(&[0.0, 2.0], 1.0), p(&[4.0, 0.0], 1.0)]),
        Choice::Move(10)
    );
    assert_eq!(clause_direction("turn left at the lamp"), Some(MoveDirection::TurnLeft));
    assert_eq!(clause_direction("go upstairs"), Some(MoveDirection::GoUpstairs));
    assert_eq!(clause_direction("stop by the bed"), None);

    let dir = tempfile::tempdir().unwrap();
    let g = NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let ix = |v: &str| g.ix(v).unwrap();
    let objects = |n: flexvln::env::NodeIx| -> Vec<String> {
        if g.id(n) == "b" {
            vec!["sofa".into(), "lamp".into()]
        } else {
            vec![]
        }
    };
    let mut followers = KeywordFollower::presets();
    // A clear guidance: everyone turns right to the lamp (b), then stops there.
    let visited = [ix("a")];
    let input = FollowerInput {
        scan: "toy",
        graph: &g,
        current: ix("a"),
        heading: 0.0,
        guidance: "Turn right to the lamp and stop",
        guidance_start: 0,
        kind: TextKind::Guidance,
        moves: 0,
        visited: &visited,
        objects_at: &objects,
    };
    let props: Vec<Proposal> = followers.iter_mut().map(|f| f.propose(&input).unwrap()).collect();
    assert_eq!(decide(&props), Decision::Agreed(Choice::Move(ix("b"))));
    let visited = [ix("a"), ix("b")];
    let input = FollowerInput {
        scan: "toy",
        graph: &g,
        current: ix("b"),
        heading: std::f64::consts::FRAC_PI_2,
        guidance: "Turn right to the lamp and stop",
        guidance_start: 0,
        kind: TextKind::Guidance,
        moves: 1,
        visited: &visited,
        objects_at: &objects,
    };
    let props: Vec<Proposal> = followers.iter_mut().map(|f| f.propose(&input).unwrap()).collect();
    assert_eq!(decide(&props), Decision::Agreed(Choice::Stop));
    // An ambiguous one: "go to" favours going straight (c), the sofa is to the right (b).
    let visited = [ix("a")];
    let input = FollowerInput {
        scan: "toy",
        graph: &g,
        current: ix("a"),
        heading: 0.6,
        guidance: "Go to the sofa",
        guidance_start: 0,
        kind: TextKind::Guidance,
        moves: 0,
        visited: &visited,
        objects_at: &objects,
    };
    let props: Vec<Proposal> = followers.iter_mut().map(|f| f.propose(&input).unwrap()).collect();
    match decide(&props) {
        Decision::Arbitrate(choices) => {
            assert!(
                choices.contains(&Choice::Move(ix("b"))) && choices.contains(&Choice::Move(ix("c"))),
                "{choices:?}"
            );
        }
        d => panic!("expected a disagreement, got {d:?}"),
    }
}

#[test]
fn precomputed_observations_load_strictly_and_answer_by_heading_bucket() {
    use flexvln::agents::flexvln::perception::precomputed::{bucket, PrecomputedObservations};
    assert_eq!(
        (
            bucket(0.0),
            bucket(PI / 2.0),
            bucket(PI * 0.8),
            bucket(-0.2),
            bucket(2.0 * PI - 0.3)
        ),
        (0, 90, 180, 0, 0)
    );
    let dir = tempfile::tempdir().unwrap();
    let g = NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let views = r#"[{"sector": "front", "scene": "a bright kitchen", "objects": ["sink"]}, {"sector": "right", "objects": []},
        {"sector": "back", "scene": "a hallway"}, {"sector": "left", "scene": "a window", "objects": ["plant", "chair"]}]"#.replace('\n', " ");
    let p = dir.path().join("obs.jsonl");
    std::fs::write(&p, format!("{{\"scan\": \"toy\", \"viewpoint\": \"a\", \"heading_deg\": 90, \"current_position\": \"a kitchen\", \"views\": {views}}}\n")).unwrap();
    let pre = PrecomputedObservations::load(&p).unwrap();
    assert_eq!(pre.len(), 1);
    let o = pre.get(&g, g.ix("a").unwrap(), 1.4).unwrap();
    assert_eq!(
        o.text(),
        "Height off ground is 0.0 meters. A kitchen. Front: a bright kitchen. Objects in 3m: sink. Right: Objects in 3m: none. \
         Back: a hallway. Objects in 3m: none. Left: a window. Objects in 3m: plant, chair."
    );
    let err = pre.get(&g, g.ix("a").unwrap(), 0.0).unwrap_err();
    assert!(
        err.contains("obs.jsonl") && err.contains("viewpoint a heading 0"),
        "{err}"
    );
    // Malformed records name the record and the field.
    let bad = |line: &str| {
        std::fs::write(&p, line).unwrap();
        PrecomputedObservations::load(&p).unwrap_err().to_string()
    };
    let e = bad(&format!(
        "{{\"scan\": \"toy\", \"viewpoint\": \"a\", \"heading_deg\": 45, \"views\": {views}}}"
    ));
    assert!(
        e.contains("record 0") && e.contains("heading_deg") && e.contains("0, 90, 180, 270"),
        "{e}"
    );
    let e = bad(r#"{"scan": "toy", "viewpoint": "a", "heading_deg": 0, "views": [{"sector": "up"}]}"#);
    assert!(e.contains("views[0].sector"), "{e}");
    let e = bad(r#"{"scan": "toy", "viewpoint": "a", "heading_deg": 0, "views": [{"sector": "front"}]}"#);
    assert!(e.contains("four views"), "{e}");
}

//! The NavGPT agent: its reply parsers (examples and a property test over arbitrary
//! Unicode), its ReAct loop through real HTTP against the loopback mock on a toy data root
//! (a full episode, stop, the step limit, an unparseable action re-asked, a viewpoint that
//! is no candidate refused, structured mode, the template history), agents side by side in
//! merge, sweep and report, and one run of each NavGPT config file against the mock (the
//! ignored tier: they need the shared data and the models).

use rand::{Rng, SeedableRng};
use serde_json::Value;
use std::path::{Path, PathBuf};

use flexvln::agents::navgpt::react::{self, Decision, ReactError};
use flexvln::agents::navgpt::{observe, summary};
use flexvln::agents::{AgentKind, EndReason, EpisodeRecord};
use flexvln::datadir::DataRoot;
use flexvln::llm::mock::{MockConfig, MockServer, Responder};
use flexvln::run::{eval, EvalOptions, EvalSummary, ExperimentConfig};

use crate::support::{shared_data, toy_scan};

fn ids(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

// ---------------------------------------------------------------------------------------
// The parsers.

#[test]
fn react_replies_are_read_strictly_in_every_form_navgpt_writes() {
    let c = ids(&["5b9b2794954e4694a45fc424a8643081", "0aa1", "b"]);
    let ok = |reply: &str| react::parse(reply, &c).unwrap_or_else(|e| panic!("{reply:?}: {e}"));
    let r = ok("Thought: the kitchen is ahead.\nAction: 5b9b2794954e4694a45fc424a8643081");
    assert_eq!(r.thought, "the kitchen is ahead.");
    assert_eq!(r.decision, Decision::Move(c[0].clone()));
    assert_eq!(ok("Thought: here.\nAction: stop").decision, Decision::Stop);
    assert_eq!(ok("Thought: done\nFinal Answer: Finished!").decision, Decision::Stop);
    // NavGPT's tool form, quotes, Markdown, numbered labels, upper-case ids.
    assert_eq!(
        ok("Thought: go\nAction: action_maker\nAction Input: \"0aa1\"").decision,
        Decision::Move("0aa1".into())
    );
    assert_eq!(
        ok("**Thought:** go\n**Action:** '0AA1'.").decision,
        Decision::Move("0aa1".into())
    );
    assert_eq!(ok("Thought 1: go\nAction 1: `b`").decision, Decision::Move("b".into()));
    assert_eq!(
        ok("Thought: go\nAction: viewpoint 'b'").decision,
        Decision::Move("b".into())
    );
    // A multi-line thought; what the model invents after `Observation:` is ignored.
    let r = ok("Thought: first,\nthen more.\nAction: b\nObservation: you arrive.\nThought: x\nAction: stop");
    assert_eq!(r.thought, "first, then more.");
    assert_eq!(r.decision, Decision::Move("b".into()));
    // No Thought label: the text before the action.
    assert_eq!(ok("I should move on.\nAction: b").thought, "I should move on.");
    // Errors, each with what the re-ask tells the model.
    assert_eq!(
        react::parse("I think I will go left.", &c),
        Err(ReactError::MissingAction)
    );
    assert_eq!(react::parse("Thought: x\nAction: ''", &c), Err(ReactError::EmptyAction));
    let e = react::parse("Thought: x\nAction: zzz", &c).unwrap_err();
    assert!(
        matches!(&e, ReactError::NotCandidate { id, .. } if id == "zzz"),
        "{e:?}"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("'0aa1'") && msg.contains("'b'") && msg.contains("or stop"),
        "{msg}"
    );
    assert!(matches!(
        react::parse("Thought: x\nAction: b\nFinal Answer: Finished!", &c),
        Err(ReactError::Contradiction { .. })
    ));
    // Two candidates named in one action is no choice.
    assert!(matches!(
        react::parse("Action: b or 0aa1", &c),
        Err(ReactError::NotCandidate { .. })
    ));
    // Nowhere to go: stop is the only answer.
    assert!(react::parse("Action: b", &[])
        .unwrap_err()
        .to_string()
        .contains("answer stop"));
}

#[test]
fn react_json_replies_follow_the_schema_with_the_candidates_as_an_enum() {
    let c = ids(&["a1", "b2"]);
    let s = react::schema(&c, true);
    assert_eq!(
        s.schema["properties"]["action"]["enum"],
        serde_json::json!(["a1", "b2", "stop"])
    );
    assert_eq!(
        react::schema(&c, false).schema["properties"]["action"]["enum"],
        serde_json::json!(["a1", "b2"])
    );
    assert_eq!(
        react::schema(&[], false).schema["properties"]["action"]["enum"],
        serde_json::json!(["stop"])
    );
    assert_eq!(s.schema["required"], serde_json::json!(["thought", "action"]));
    let r = react::parse(r#"{"thought": "go", "action": "b2"}"#, &c).unwrap();
    assert_eq!(r.decision, Decision::Move("b2".into()));
    assert_eq!(
        react::parse("```json\n{\"thought\": \"\", \"action\": \"stop\"}\n```", &c)
            .unwrap()
            .decision,
        Decision::Stop
    );
    for bad in [
        r#"{"thought": "go", "action": "c3"}"#,
        r#"{"thought": "go"}"#,
        r#"{"thought": "go", "action": "a1", "extra": 1}"#,
        r#"{"thought": "go", "action": 3}"#,
        r#"{"thought": "go", "action": "viewpoint a1"}"#,
        r#"{"thought": "go", "action": "a1""#,
    ] {
        assert!(react::parse(bad, &c).is_err(), "{bad}");
    }
}

#[test]
fn summaries_are_read_cut_at_a_word_and_never_empty() {
    assert_eq!(
        summary::parse("History: I left the hall.", 100).unwrap(),
        "I left the hall."
    );
    assert_eq!(summary::parse("**History**: a\n b", 100).unwrap(), "a b");
    assert_eq!(summary::parse("I left the hall.", 100).unwrap(), "I left the hall.");
    assert_eq!(
        summary::parse(r#"{"history": "in the kitchen"}"#, 100).unwrap(),
        "in the kitchen"
    );
    assert!(summary::parse("History:   ", 100).is_err());
    assert!(summary::parse(r#"{"summary": "x"}"#, 100).is_err());
    // The format's placeholder, as SmolLM2 wrote it, in every form: refused, saying why.
    for placeholder in [
        "History: <the updated history>",
        "<the updated history>",
        r#"{"history": "<the updated history>"}"#,
        "History: \"<the updated history>\"",
        "  < anything in brackets >  ",
    ] {
        let e = summary::parse(placeholder, 100).unwrap_err();
        assert!(e.to_string().contains("placeholder"), "{placeholder}: {e}");
    }
    // Text with brackets in it is a history.
    assert_eq!(
        summary::parse("History: <a> then the hall <b>", 100).unwrap(),
        "<a> then the hall <b>"
    );
    assert_eq!(
        summary::parse("History: moved 2 < 3 m.", 100).unwrap(),
        "moved 2 < 3 m."
    );
    assert_eq!(summary::parse("History: one two three four", 12).unwrap(), "one two…");
    assert_eq!(summary::cut("ééééé", 3), "ééé…");
    assert!(summary::schema(300).schema["properties"]["history"]["maxLength"] == 300);
}

#[test]
fn the_scratchpad_keeps_its_tail_at_a_line_start_on_any_characters() {
    let text = "\nThought: ä\nAction: b\nObservation: 日本語の部屋\n".repeat(50);
    let kept = react::keep_tail(&text, 300);
    assert!(kept.starts_with("\n(earlier steps left out)\n"));
    assert!(kept.chars().count() <= 300 + 30);
    assert!(text.ends_with(kept.trim_start_matches("\n(earlier steps left out)\n")));
    assert_eq!(react::keep_tail("short", 300), "short");
}

/// Random text built from the replies' own pieces and from characters of every width.
fn arbitrary_text(rng: &mut impl Rng, candidates: &[String]) -> String {
    const PIECES: &[&str] = &[
        "Thought:",
        "Action:",
        "Action Input:",
        "Final Answer:",
        "Observation:",
        "History:",
        "**",
        "'",
        "\"",
        "`",
        "stop",
        "Finished!",
        "action_maker",
        "\n",
        " ",
        ":",
        "{",
        "}",
        "```json",
        "{\"thought\": \"",
        "\", \"action\": \"",
        "\"}",
        "{\"history\": \"",
    ];
    const RANGES: &[(u32, u32)] = &[
        (0x20, 0x7e),
        (0x0, 0x1f),
        (0xa0, 0x24f),
        (0x300, 0x36f),
        (0x590, 0x6ff),
        (0x3040, 0x30ff),
        (0x4e00, 0x4fff),
        (0x200b, 0x200f),
        (0xfe00, 0xfe0f),
        (0x1f300, 0x1f6ff),
        (0x10ffff - 16, 0x10ffff),
    ];
    let mut s = String::new();
    for _ in 0..rng.gen_range(0..40) {
        match rng.gen_range(0..4) {
            0 => s.push_str(PIECES[rng.gen_range(0..PIECES.len())]),
            1 if !candidates.is_empty() => s.push_str(&candidates[rng.gen_range(0..candidates.len())]),
            _ => {
                let (lo, hi) = RANGES[rng.gen_range(0..RANGES.len())];
                for _ in 0..rng.gen_range(1..6) {
                    if let Some(c) = char::from_u32(rng.gen_range(lo..=hi)) {
                        s.push(c);
                    }
                }
            }
        }
    }
    s
}

#[test]
fn the_parsers_never_panic_and_only_ever_move_to_a_candidate_on_any_unicode() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let candidates = ids(&["5b9b2794954e4694a45fc424a8643081", "a", "日本", "é"]);
    let mut moves = 0;
    for i in 0..20_000 {
        let n = i % (candidates.len() + 1);
        let cands = &candidates[..n];
        let text = arbitrary_text(&mut rng, &candidates);
        match react::parse(&text, cands) {
            Ok(r) => {
                if let Decision::Move(id) = &r.decision {
                    assert!(cands.contains(id), "{text:?} moved to {id}, not among {cands:?}");
                    moves += 1;
                }
            }
            Err(e) => assert!(!e.to_string().is_empty()),
        }
        let max = rng.gen_range(1..80);
        if let Ok(s) = summary::parse(&text, max) {
            assert!(s.chars().count() <= max + 1, "{s:?} over {max}");
            assert!(!s.trim().is_empty());
        }
        let kept = react::keep_tail(&text, rng.gen_range(0..60));
        assert!(kept.len() <= text.len() + 30);
        // The mock's scripted replies read any prompt too.
        let body = serde_json::json!({"messages": [
            {"role": "system", "content": if i % 2 == 0 { "one navigable viewpoint per step" } else { "You keep the navigation history" }},
            {"role": "user", "content": text},
        ]});
        assert!(flexvln::agents::navgpt::scripted::reply(&body).is_some());
    }
    assert!(moves > 100, "the generator reaches the move branch: {moves}");
}

// ---------------------------------------------------------------------------------------
// The loop, through real HTTP against the mock, on a toy data root.

/// The toy scan (`support::toy_scan`: a-b-c triangle, c-d upstairs, e isolated), its objects
/// and two REVERIE episodes on split `toy`.
fn toy_root(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    toy_scan(&data);
    // FlexVLN runs on this root read the house regions for their scenes.
    crate::support::toy_regions(&data);
    std::fs::create_dir_all(data.join("reverie")).unwrap();
    std::fs::write(
        data.join("reverie/BBoxes.json"),
        r#"{"toy_c": {"7": {"name": "sofa", "visible_pos": [12], "bbox2d": [[0,0,1,1]]}},
            "toy_b": {"8": {"name": "lamp", "visible_pos": [15], "bbox2d": [[0,0,1,1]]},
                      "9": {"name": "rug", "visible_pos": [3], "bbox2d": [[0,0,1,1]]}}}"#,
    )
    .unwrap();
    std::fs::write(
        data.join("reverie/REVERIE_toy.json"),
        r#"[{"id": "1_7", "scan": "toy", "path": ["a", "b", "c"], "heading": 0.0, "objId": 7, "instructions": ["Find the sofa"]},
            {"id": "2_8", "scan": "toy", "path": ["d", "c", "b"], "heading": 0.0, "objId": 8, "instructions": ["Go down and find the lamp"]}]"#,
    )
    .unwrap();
    data
}

fn text_of(body: &Value, i: usize) -> String {
    let c = &body["messages"][i]["content"];
    c.as_str().map(str::to_string).unwrap_or_default()
}

fn role(body: &Value) -> &'static str {
    let sys = text_of(body, 0);
    if sys.contains("one navigable viewpoint per step") {
        "step"
    } else if sys.contains("You keep the navigation history") {
        "summary"
    } else if sys.contains("kind of place") {
        "perception"
    } else {
        "other"
    }
}

/// An experiment on the toy split with one model at `url`.
fn write_config(dir: &Path, url: &str, extra: &str) -> PathBuf {
    let p = dir.join("navgpt.toml");
    let text = format!(
        "agent = \"navgpt\"\n\
         [llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n{extra_model}\
         [llm.roles]\nnavgpt = \"m\"\nnavgpt_summary = \"m\"\nperception = \"m\"\n\
         [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\nmode = \"off\"\n\
         [run]\ndataset = \"reverie\"\nsplit = \"toy\"\nconcurrency = 2\n\
         [locator]\nranker = \"none\"\n{extra}",
        extra_model = if extra.contains("#structured") {
            "structured = \"json_schema\"\n"
        } else {
            ""
        }
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn records(out: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

struct Toy {
    dir: tempfile::TempDir,
    data: PathBuf,
    server: MockServer,
}

impl Toy {
    fn new(responder: impl Fn(&Value) -> String + Send + Sync + 'static) -> Toy {
        let dir = tempfile::tempdir().unwrap();
        let data = toy_root(dir.path());
        let server = MockServer::spawn(MockConfig {
            responder: Responder::from_fn(responder),
            ..Default::default()
        })
        .unwrap();
        Toy { dir, data, server }
    }

    fn eval(&self, extra: &str, episodes: &[&str], out: &str) -> EvalSummary {
        let config = write_config(self.dir.path(), &self.server.base_url(), extra);
        eval(
            &DataRoot::at(&self.data),
            &EvalOptions {
                config,
                out: self.dir.path().join(out),
                episodes: Some(ids(episodes)),
                ..Default::default()
            },
        )
        .unwrap()
    }

    fn steps(&self) -> Vec<String> {
        self.server
            .requests()
            .into_iter()
            .filter(|r| role(&r.body) == "step")
            .map(|r| text_of(&r.body, 1))
            .collect()
    }
}

fn position(body: &Value) -> Option<String> {
    (role(body) == "perception").then(|| "Position: a hallway".to_string())
}

#[test]
fn a_full_episode_walks_the_graph_summarises_each_move_and_stops() {
    let toy = Toy::new(|b| position(b).unwrap_or_else(|| flexvln::agents::scripted_reply(b)));
    let s = toy.eval("", &["1_7_0"], "run");
    assert_eq!(
        s.end_reasons.get("finished"),
        Some(&1),
        "{:?}",
        records(&toy.dir.path().join("run"))
    );
    let rec = &records(&toy.dir.path().join("run"))[0];
    let path: Vec<&str> = rec.trajectory.iter().map(|s| s.viewpoint.as_str()).collect();
    // From a: b and c are navigable; the scripted agent takes the direction with objects,
    // never revisits, and stops when every neighbour has been seen.
    assert_eq!(path[0], "a");
    let g = flexvln::env::NavGraph::load("toy", &toy.data.join("connectivity/toy_connectivity.json")).unwrap();
    for w in path.windows(2) {
        assert!(g.is_neighbour(g.ix(w[0]).unwrap(), g.ix(w[1]).unwrap()), "{path:?}");
    }
    let moves = path.len() - 1;
    assert!(moves >= 2, "{path:?}");
    assert_eq!(rec.steps.len(), moves + 1, "one step per move, then stop");
    assert_eq!(rec.steps.last().unwrap().action, "stop");
    assert_eq!(rec.planner_calls as usize, moves + 1);
    assert!(rec.steps[..moves].iter().all(|s| s.summary.is_some()));
    assert!(rec.plans.is_empty());
    // Calls: a step per decision, a summary per move, positions once per viewpoint.
    let by = &s.ledger.by_role;
    assert_eq!(by["navgpt"].calls as usize, moves + 1);
    assert_eq!(by["navgpt_summary"].calls as usize, moves);
    assert_eq!(by["perception"].calls as usize, {
        let mut v = path.clone();
        v.sort();
        v.dedup();
        v.len()
    });
    assert_eq!(rec.llm_calls, s.ledger.total.calls);
    // What the LLM read: the observation with the candidates, then the scratchpad with the
    // summary of each earlier move and the full observation of the current viewpoint.
    let prompts = toy.steps();
    assert!(prompts[0].contains("Instruction: Find the sofa"), "{}", prompts[0]);
    assert!(
        prompts[0].contains("Viewpoint 'a'. Height off ground is 0.0 meters. A hallway."),
        "{}",
        prompts[0]
    );
    assert!(
        prompts[0].contains("Navigable viewpoints: 'b' (right 90 degrees, 3.0 m)"),
        "{}",
        prompts[0]
    );
    let last = prompts.last().unwrap();
    assert!(last.contains("Navigation started at viewpoint 'a'"), "{last}");
    assert!(last.contains(&format!("Action: {}", path[1])), "{last}");
    assert!(last.contains(rec.steps[0].summary.as_deref().unwrap()), "{last}");
    assert!(
        last.contains(&format!("Observation: Viewpoint '{}'", path[moves])),
        "{last}"
    );
    // The manifest records the agent and only the prompts it reads.
    let m: Value = serde_json::from_slice(&std::fs::read(toy.dir.path().join("run/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["agent"], "navgpt");
    let prompts = m["prompts"].as_object().unwrap();
    assert!(prompts.contains_key("navgpt/system") && prompts.contains_key("perception/position_system"));
    assert!(!prompts.contains_key("planner/role"), "{prompts:?}");
    assert_eq!(m["config"]["agent"], "navgpt");
}

#[test]
fn stop_ends_the_walk_but_not_before_the_first_move() {
    // Stop whenever asked first; moved to the first candidate when re-asked.
    let toy = Toy::new(|b| {
        if let Some(p) = position(b) {
            return p;
        }
        if role(b) == "summary" {
            return "History: moved once.".into();
        }
        if b["messages"].as_array().map(Vec::len).unwrap_or(0) > 2 {
            let user = text_of(b, 1);
            let nav = user.split("Navigable viewpoints: '").nth(1).unwrap();
            return format!("Thought: then I move.\nAction: {}", nav.split('\'').next().unwrap());
        }
        "Thought: the sofa is here.\nAction: stop".into()
    });
    let s = toy.eval("", &["1_7_0", "2_8_0"], "run");
    assert_eq!(s.end_reasons.get("finished"), Some(&2));
    for r in records(&toy.dir.path().join("run")) {
        assert_eq!(r.trajectory.len(), 2, "one move, then stop");
        assert_eq!(r.steps.len(), 2);
        assert_eq!(r.steps[0].thought, "then I move.");
        assert_eq!(
            (r.steps[1].action.as_str(), r.steps[1].thought.as_str()),
            ("stop", "the sofa is here.")
        );
        assert!(r.steps[1].summary.is_none());
    }
    // Per episode: the refused stop, its re-ask, the stop; one summary.
    assert_eq!(s.ledger.by_role["navgpt"].calls, 6);
    assert_eq!(s.ledger.by_role["navgpt"].reasks, 2);
    assert_eq!(s.ledger.by_role["navgpt_summary"].calls, 2);
    let reask = toy
        .server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "step" && r.body["messages"].as_array().unwrap().len() == 4)
        .unwrap();
    assert!(
        text_of(&reask.body, 3).contains("navigation starts with a move"),
        "{}",
        reask.body
    );
}

/// Always move to the first listed candidate (the smallest turn): a walk that never stops.
fn restless(b: &Value) -> String {
    if let Some(p) = position(b) {
        return p;
    }
    if role(b) == "summary" {
        return "History: walked on.".into();
    }
    let user = text_of(b, 1);
    let current = &user[user.rfind("Viewpoint '").unwrap()..];
    let nav = current.split("Navigable viewpoints: '").nth(1).unwrap();
    let id = nav.split('\'').next().unwrap();
    format!("Thought: onwards.\nAction: {id}")
}

#[test]
fn the_step_limit_ends_the_walk_and_the_last_move_gets_no_summary() {
    let toy = Toy::new(restless);
    let s = toy.eval("[navgpt]\nmax_steps = 3\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    let rec = &records(&toy.dir.path().join("run"))[0];
    assert_eq!(rec.end_reason, EndReason::StepCap);
    assert_eq!(rec.trajectory.len(), 4, "three moves");
    assert_eq!(rec.steps.len(), 3);
    assert!(rec.steps[2].summary.is_none());
    assert_eq!(s.ledger.by_role["navgpt"].calls, 3);
    assert_eq!(s.ledger.by_role["navgpt_summary"].calls, 2);
    // run.max_steps caps the moves too.
    let s = toy.eval("[navgpt]\nmax_steps = 10\n", &["2_8_0"], "run2");
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    let config = write_config(toy.dir.path(), &toy.server.base_url(), "");
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("concurrency = 2", "concurrency = 2\nmax_steps = 2");
    std::fs::write(&config, text).unwrap();
    let s = eval(
        &DataRoot::at(&toy.data),
        &EvalOptions {
            config,
            out: toy.dir.path().join("run3"),
            episodes: Some(ids(&["1_7_0"])),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    assert_eq!(
        records(&toy.dir.path().join("run3"))[0].trajectory.len(),
        3,
        "two moves"
    );
}

/// Answers the first ask of each step with `first`, re-asks with `then`.
fn flaky(first: &'static str, then: &'static str) -> impl Fn(&Value) -> String + Send + Sync {
    move |b| {
        if let Some(p) = position(b) {
            return p;
        }
        if role(b) != "step" {
            return "History: moved.".into();
        }
        let reasked = b["messages"].as_array().map(Vec::len).unwrap_or(0) > 2;
        if reasked {
            then.to_string()
        } else {
            first.to_string()
        }
    }
}

#[test]
fn an_unparseable_action_is_reasked_with_the_reason() {
    let toy = Toy::new(flaky("I would go to the sofa, I think.", "Thought: better.\nAction: c"));
    let s = toy.eval("[navgpt]\nmax_steps = 1\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    assert_eq!(records(&toy.dir.path().join("run"))[0].trajectory[1].viewpoint, "c");
    assert_eq!(s.ledger.by_role["navgpt"].calls, 2);
    assert_eq!(s.ledger.by_role["navgpt"].reasks, 1);
    let reask = toy
        .server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "step" && r.body["messages"].as_array().unwrap().len() == 4)
        .unwrap();
    let m = &reask.body["messages"];
    assert_eq!(m[2]["content"], "I would go to the sofa, I think.");
    assert!(text_of(&reask.body, 3).contains("missing `Action:` line"), "{}", m[3]);
}

#[test]
fn a_viewpoint_that_is_not_navigable_is_refused_and_reasked_within_the_bound() {
    // Refused once, then a candidate.
    let toy = Toy::new(flaky("Thought: x\nAction: e", "Thought: right.\nAction: b"));
    let s = toy.eval("[navgpt]\nmax_steps = 1\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    assert_eq!(records(&toy.dir.path().join("run"))[0].trajectory[1].viewpoint, "b");
    let reask = toy
        .server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "step" && r.body["messages"].as_array().unwrap().len() == 4)
        .unwrap();
    let why = text_of(&reask.body, 3);
    assert!(
        why.contains("viewpoint `e` is not navigable from here") && why.contains("'b'") && why.contains("'c'"),
        "{why}"
    );
    // Refused every time: the episode ends with the error after 1 + max_reasks asks, at the start.
    let toy = Toy::new(flaky("Thought: x\nAction: e", "Thought: x\nAction: d"));
    let s = toy.eval("[navgpt]\nmax_reasks = 2\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("error"), Some(&1));
    let rec = &records(&toy.dir.path().join("run"))[0];
    assert!(
        rec.error.as_deref().unwrap().contains("after 3 ask(s)"),
        "{:?}",
        rec.error
    );
    assert!(
        rec.error.as_deref().unwrap().contains("`d` is not navigable"),
        "{:?}",
        rec.error
    );
    assert_eq!(rec.trajectory.len(), 1);
    assert_eq!(s.ledger.by_role["navgpt"].calls, 3);
}

#[test]
fn structured_mode_sends_the_candidates_as_an_enum_and_reads_json() {
    let toy = Toy::new(|b| {
        if role(b) == "perception" {
            return r#"{"position": "a hallway"}"#.into();
        }
        flexvln::agents::scripted_reply(b)
    });
    let s = toy.eval("#structured\n", &["1_7_0"], "run");
    assert_eq!(
        s.end_reasons.get("finished"),
        Some(&1),
        "{:?}",
        records(&toy.dir.path().join("run"))[0].error
    );
    let reqs = toy.server.requests();
    let first = reqs.iter().find(|r| role(&r.body) == "step").unwrap();
    let schema = &first.body["response_format"]["json_schema"]["schema"];
    let mut actions: Vec<String> = schema["properties"]["action"]["enum"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    actions.sort();
    assert_eq!(actions, ["b", "c"], "no stop before the first move");
    let later = reqs.iter().filter(|r| role(&r.body) == "step").nth(1).unwrap();
    let enum_later = &later.body["response_format"]["json_schema"]["schema"]["properties"]["action"]["enum"];
    assert!(
        enum_later.as_array().unwrap().iter().any(|v| v == "stop"),
        "{enum_later}"
    );
    assert!(text_of(&first.body, 0).contains("Reply with one JSON object"));
    let summary = reqs.iter().find(|r| role(&r.body) == "summary").unwrap();
    assert!(summary.body["response_format"]["json_schema"]["schema"]["properties"]["history"].is_object());
}

/// `restless`, whose summariser first writes the format's placeholder, as SmolLM2 did.
fn placeholder_first(b: &Value) -> String {
    if role(b) == "summary" && b["messages"].as_array().map(Vec::len).unwrap_or(0) <= 2 {
        return "History: <the updated history>".into();
    }
    restless(b)
}

#[test]
fn the_structured_summary_prompt_shows_no_placeholder_to_copy() {
    // With `{"history": "<the updated history>"}` in the prompt, SmolLM2 under the JSON
    // grammar copied the placeholder in every episode (refused three times: the episode
    // ended with an error at its first summary).
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts/navgpt/summary_system_json.txt");
    let text = std::fs::read_to_string(p).unwrap();
    assert!(!text.contains('<') && !text.contains('>'), "{text}");
    assert!(text.contains("\"history\""), "{text}");
}

#[test]
fn a_summary_that_only_repeats_the_placeholder_is_reasked() {
    let toy = Toy::new(placeholder_first);
    let s = toy.eval("[navgpt]\nmax_steps = 3\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("step_cap"), Some(&1));
    // Two summaries (the last move gets none), each refused once and re-asked.
    assert_eq!(s.ledger.by_role["navgpt_summary"].calls, 4);
    assert_eq!(s.ledger.by_role["navgpt_summary"].reasks, 2);
    let rec = &records(&toy.dir.path().join("run"))[0];
    assert_eq!(rec.steps[0].summary.as_deref(), Some("walked on."));
    assert_eq!(rec.steps[1].summary.as_deref(), Some("walked on."));
    let reask = toy
        .server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "summary" && r.body["messages"].as_array().unwrap().len() == 4)
        .unwrap();
    assert_eq!(reask.body["messages"][2]["content"], "History: <the updated history>");
    assert!(text_of(&reask.body, 3).contains("placeholder"), "{}", reask.body);
    // The next step's prompt shows the history, never the placeholder.
    assert!(toy
        .server
        .requests()
        .iter()
        .filter(|r| role(&r.body) == "step")
        .all(|r| !text_of(&r.body, 1).contains("<the updated history>")));
}

#[test]
fn the_template_history_needs_no_summary_call() {
    let toy = Toy::new(|b| position(b).unwrap_or_else(|| flexvln::agents::scripted_reply(b)));
    let s = toy.eval("[navgpt]\nhistory = \"template\"\n", &["1_7_0"], "run");
    assert_eq!(s.end_reasons.get("finished"), Some(&1));
    assert!(!s.ledger.by_role.contains_key("navgpt_summary"));
    let rec = &records(&toy.dir.path().join("run"))[0];
    let first = rec.steps[0].summary.as_deref().unwrap();
    assert!(
        first.starts_with("Turned ") && first.contains("It is a hallway."),
        "{first}"
    );
}

// ---------------------------------------------------------------------------------------
// Agents side by side: config, merge, sweep, report.

#[test]
fn the_agent_key_names_the_agent_and_bad_values_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("e.toml");
    let load = |text: &str| {
        std::fs::write(&p, text).unwrap();
        ExperimentConfig::load(&p)
    };
    let model = "[llm.models.m]\nmodel = \"x\"\nbase_url = \"http://127.0.0.1:1\"\n";
    assert_eq!(load(model).unwrap().agent(), AgentKind::Flexvln);
    assert_eq!(
        load(&format!("agent = \"navgpt\"\n{model}")).unwrap().agent(),
        AgentKind::Navgpt
    );
    let e = load(&format!("agent = \"mapgpt\"\n{model}")).unwrap_err().to_string();
    assert!(
        e.contains("e.toml") && e.contains("`flexvln` or `navgpt`") && e.contains("mapgpt"),
        "{e}"
    );
    let e = load(&format!("{model}[agent]\nkind = \"navgpt\"\n"))
        .unwrap_err()
        .to_string();
    // A table is no agent name: the error points at its line.
    assert!(
        e.contains("e.toml") && e.contains("line 5") && e.contains("expected `flexvln` or `navgpt`"),
        "{e}"
    );
    let e = load(&format!("agent = \"navgpt\"\n{model}[navgpt]\nmax_steps = 0\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("navgpt.max_steps"), "{e}");
    let e = load(&format!("agent = \"navgpt\"\n{model}[run]\nmode = \"follower\"\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("run.mode"), "{e}");
    // Roles: NavGPT needs its own, not FlexVLN's.
    let cfg = load(&format!("agent = \"navgpt\"\n{model}[llm.roles]\nnavgpt = \"m\"\n")).unwrap();
    let e = cfg.check_roles(&p).unwrap_err().to_string();
    assert!(
        e.contains("llm.roles.navgpt_summary") && e.contains("navgpt agent"),
        "{e}"
    );
    assert_eq!(
        cfg.roles_needed(),
        ["navgpt", "navgpt_summary", "perception", "locator"]
    );
    // A FlexVLN experiment's effective config (and hash) leaves the new keys out; NavGPT's
    // round-trips through TOML (a sweep's config.toml).
    let flex = load(model).unwrap();
    let v = serde_json::to_value(&flex).unwrap();
    assert!(v.get("agent").is_none() && v.get("navgpt").is_none(), "{v}");
    let nav = load(&format!("agent = \"navgpt\"\n{model}[navgpt]\nmax_steps = 4\n")).unwrap();
    let back: ExperimentConfig = toml::from_str(&toml::to_string(&nav).unwrap()).unwrap();
    assert_eq!(back, nav);
    // A sweep's config.toml spells the defaults out, and reads back the same.
    let text = flexvln::run::sweep::effective_experiment_toml(&flex);
    assert!(
        text.starts_with("agent = \"flexvln\"") && text.contains("[navgpt]"),
        "{text}"
    );
    assert_eq!(toml::from_str::<ExperimentConfig>(&text).unwrap(), flex);
    assert_ne!(nav.sha256(), flex.sha256());
}

#[test]
fn merge_refuses_mixing_agents_and_the_report_shows_them_side_by_side() {
    let toy = Toy::new(|b| position(b).unwrap_or_else(|| flexvln::agents::scripted_reply(b)));
    let url = toy.server.base_url();
    toy.eval("", &["1_7_0", "2_8_0"], "navgpt");
    // FlexVLN on the same split, keyword followers (no model files).
    let flex = toy.dir.path().join("flexvln.toml");
    std::fs::write(
        &flex,
        format!(
            "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nperception = \"m\"\n[llm.cache]\nmode = \"off\"\n\
             [run]\ndataset = \"reverie\"\nsplit = \"toy\"\n[locator]\nranker = \"none\"\n\
             [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-objects\", \"builtin:keyword-map\"]\n"
        ),
    )
    .unwrap();
    let root = DataRoot::at(&toy.data);
    eval(
        &root,
        &EvalOptions {
            config: flex,
            out: toy.dir.path().join("flexvln"),
            ..Default::default()
        },
    )
    .unwrap();
    let runs = [toy.dir.path().join("navgpt"), toy.dir.path().join("flexvln")];
    let e = flexvln::run::merge::merge(&root, &runs, &toy.dir.path().join("merged"), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("agent `flexvln`") && e.contains("ran `navgpt`"), "{e}");
    let report = flexvln::report::build(
        &root,
        &flexvln::report::ReportOptions {
            runs: runs.to_vec(),
            plots: 2,
            plot_episodes: None,
            ci: Default::default(),
        },
    )
    .unwrap();
    let md = &report.markdown;
    assert!(md.contains("| Run | Agent | Config |"), "{md}");
    assert!(md.contains("| navgpt | navgpt | navgpt |"), "{md}");
    let table = md.split("Agents side by side").nth(1).expect("the agents table");
    let table = table.split("\n#").next().unwrap();
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| navgpt |") || l.starts_with("| flexvln |"))
        .collect();
    assert_eq!(rows.len(), 2, "{table}");
    assert!(report.html.contains("Navigation started") || report.html.contains("class=\"guidances\""));
}

#[test]
fn a_sweep_runs_both_agents_in_one_session_and_lists_each_runs_agent() {
    let toy = Toy::new(|b| position(b).unwrap_or_else(|| flexvln::agents::scripted_reply(b)));
    let url = toy.server.base_url();
    let navgpt = write_config(toy.dir.path(), &url, "");
    let flex = toy.dir.path().join("flexvln.toml");
    std::fs::write(
        &flex,
        format!(
            "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n\
             [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nperception = \"m\"\nnavgpt = \"m\"\nnavgpt_summary = \"m\"\n[llm.cache]\nmode = \"off\"\n\
             [run]\ndataset = \"reverie\"\nsplit = \"toy\"\nconcurrency = 2\n[locator]\nranker = \"none\"\n\
             [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-objects\", \"builtin:keyword-map\"]\n"
        ),
    )
    .unwrap();
    // The NavGPT run is the FlexVLN file with the agent set: its model key means the same.
    let sweep = toy.dir.path().join("sweep.toml");
    std::fs::write(
        &sweep,
        format!(
            "[sweep]\nname = \"agents\"\n[[runs]]\nname = \"flex\"\nconfig = \"{}\"\n[[runs]]\nname = \"nav\"\nconfig = \"{}\"\nset = {{ agent = \"navgpt\" }}\n",
            flex.display(),
            flex.display()
        ),
    )
    .unwrap();
    let _ = navgpt;
    let root = DataRoot::at(&toy.data);
    let opts = flexvln::run::sweep::SweepOptions {
        file: sweep.clone(),
        out: toy.dir.path().join("sweep"),
        resume: false,
        dry_run: true,
        concurrency: None,
        max_usd: None,
        limit: None,
        shard: None,
        progress: false,
        base: None,
        prompts_dir: None,
        data_dir: None,
    };
    let (_, rows) = flexvln::run::sweep::plan(&root, &opts).unwrap();
    assert_eq!(
        rows.iter()
            .map(|r| (r.name.as_str(), r.agent.as_str()))
            .collect::<Vec<_>>(),
        [("flex", "flexvln"), ("nav", "navgpt")]
    );
    assert!(flexvln::run::sweep::plan_table(&rows).contains("nav   navgpt"));
    let s = flexvln::run::sweep::sweep(&root, &flexvln::run::sweep::SweepOptions { dry_run: false, ..opts }).unwrap();
    assert_eq!(
        s.rows.iter().map(|r| r.status.as_str()).collect::<Vec<_>>(),
        ["finished", "finished"]
    );
    assert_eq!(s.rows[1].agent, "navgpt");
    let m: Value =
        serde_json::from_slice(&std::fs::read(toy.dir.path().join("sweep/nav/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["agent"], "navgpt");
    let nav = records(&toy.dir.path().join("sweep/nav"));
    assert!(nav.iter().all(|r| !r.steps.is_empty() && r.plans.is_empty()));
    let flex = records(&toy.dir.path().join("sweep/flex"));
    assert!(flex.iter().all(|r| r.steps.is_empty() && !r.plans.is_empty()));
}

// ---------------------------------------------------------------------------------------
// The NavGPT config files.

const CONFIGS: [&str; 4] = [
    "navgpt_reverie_val_unseen_gpt4o_mini.toml",
    "navgpt_ablation_gpt4o_mini.toml",
    "navgpt_r2r_val_unseen_gpt4.toml",
    "navgpt_local_smollm2.toml",
];

fn config_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs")
}

#[test]
fn the_navgpt_configs_parse_validate_and_name_the_papers_settings() {
    for name in CONFIGS {
        let p = config_dir().join(name);
        let cfg = ExperimentConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.agent(), AgentKind::Navgpt, "{name}");
        cfg.check_roles(&p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.navgpt.max_steps, 10, "{name}: NavGPT's own limit");
        assert!(cfg.roles_needed().contains(&"navgpt_summary"), "{name}");
    }
    let load = |n: &str| ExperimentConfig::load(&config_dir().join(n)).unwrap();
    let ablation = load("navgpt_ablation_gpt4o_mini.toml");
    assert_eq!(
        format!("{:?}", ablation.run.subset),
        format!("{:?}", load("ablation_planner_gpt4o_mini.toml").run.subset)
    );
    assert_eq!(ablation.llm.models["gpt4o-mini"].model, "gpt-4o-mini");
    let r2r = load("navgpt_r2r_val_unseen_gpt4.toml");
    assert_eq!(r2r.llm.models["gpt4"].model, "gpt-4");
    assert_eq!(r2r.run.dataset, flexvln::run::config::DatasetName::R2r);
    assert!(!r2r.roles_needed().contains(&"locator"));
    let local = load("navgpt_local_smollm2.toml");
    assert!(local.llm.models["smollm2"].structured.is_on());
    // The sweep of both agents expands to one run of each.
    let sweep = flexvln::run::sweep::Sweep::load(&config_dir().join("sweep_agents_ablation.toml")).unwrap();
    assert_eq!(
        sweep.runs.iter().map(|r| r.config.agent()).collect::<Vec<_>>(),
        [AgentKind::Flexvln, AgentKind::Navgpt]
    );
}

/// `name` with its models pointed at `url` (spawned engines off, caching off).
fn against_mock(dir: &Path, name: &str, url: &str) -> PathBuf {
    let cfg = ExperimentConfig::load(&config_dir().join(name)).unwrap();
    let mut text = format!("extends = \"{}\"\n", config_dir().join(name).display());
    for key in cfg.llm.models.keys() {
        text.push_str(&format!(
            "[llm.models.{key}]\nbase_url = \"{url}\"\nspawn = false\nrpm = 100000\ntpm = 100000000\n"
        ));
    }
    text.push_str("[llm.cache]\nmode = \"off\"\n[run]\nconcurrency = 4\n");
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn each_navgpt_config_runs_a_couple_of_episodes_against_the_mock() {
    let data = shared_data();
    crate::support::ort_ready();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::scripted_reply),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    for name in CONFIGS {
        let config = against_mock(dir.path(), name, &server.base_url());
        let before = server.request_count();
        let s = eval(
            &DataRoot::at(&data),
            &EvalOptions {
                config,
                out: dir.path().join(name.trim_end_matches(".toml")),
                limit: Some(2),
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(s.episodes, 2, "{name}");
        let recs = records(&dir.path().join(name.trim_end_matches(".toml")));
        assert!(
            recs.iter()
                .all(|r| matches!(r.end_reason, EndReason::Finished | EndReason::StepCap)),
            "{name}: {:?}",
            recs.iter().map(|r| (&r.end_reason, &r.error)).collect::<Vec<_>>()
        );
        assert!(
            recs.iter().all(|r| r.trajectory.len() > 1),
            "{name}: the scripted agent moves"
        );
        let reverie = !name.contains("r2r");
        assert_eq!(
            recs.iter().all(|r| r.pred_obj_id.is_some()),
            reverie,
            "{name}: the locator grounds REVERIE"
        );
        assert!(server.request_count() > before + 4, "{name}");
        assert!(s.ledger.by_role.contains_key("navgpt") && s.ledger.by_role.contains_key("navgpt_summary"));
    }
}

#[test]
fn observation_text_lists_each_candidate_in_its_direction() {
    let dir = tempfile::tempdir().unwrap();
    let g = flexvln::env::NavGraph::load("toy", &toy_scan(dir.path())).unwrap();
    let c = g.ix("c").unwrap();
    // Facing north (heading 0) at c (3,4): a lies at (0,0) behind-left, b at (3,0) behind,
    // d at (3,5) ahead and a floor up.
    let cands = observe::candidates(&g, c, 0.0);
    assert_eq!(cands[0].id, "d");
    assert_eq!(cands[0].stairs, Some("upstairs"));
    let obs = flexvln::agents::flexvln::perception::annotations::from_annotations(&g, c, 0.0, &[], None);
    let text = observe::text(&obs, &cands);
    let up = format!("'d' (ahead, {:.1} m, upstairs)", cands[0].distance_m);
    assert!(
        text.contains(&format!(
            "Front (left 45 to right 45): Objects in 3m: none. Navigable viewpoints: {up}."
        )),
        "{text}"
    );
    assert!(text.contains("Back (right 135 to left 135): Objects in 3m: none. Navigable viewpoints: 'a' (left 143 degrees, 5.0 m), 'b' (right 180 degrees, 4.0 m)."), "{text}");
    assert!(
        text.contains("Right (right 45 to right 135): Objects in 3m: none. Navigable viewpoints: none."),
        "{text}"
    );
    assert!(!observe::scene_text(&obs).contains("Navigable"));
    let moved = observe::action_text(&cands[0]);
    assert_eq!(
        moved,
        format!(
            "Kept the heading and moved {:.1} m to viewpoint 'd' (upstairs).",
            cands[0].distance_m
        )
    );
}

//! No reply can panic a parser: every reply parser of the agent (planner, verifier, arbiter,
//! locator, position, the `vlm` view descriptions, the structured-JSON reader and the
//! followers' text reading of a guidance) takes any Unicode string. Property tests over
//! arbitrary strings and over lines that start like the labels the parsers look for, plus the
//! known cases: lines that start with CJK text, fullwidth colons, emoji, where byte-offset
//! slicing (`l[..8]`) used to panic.

use proptest::prelude::*;

use flexvln::agents::flexvln::describe::MoveText;
use flexvln::agents::flexvln::followers::{arbiter, text};
use flexvln::agents::flexvln::locator::reply as locator;
use flexvln::agents::flexvln::perception::{position, vlm};
use flexvln::agents::flexvln::planner::reply as planner;
use flexvln::agents::flexvln::verifier::reply as verifier;
use flexvln::env::MoveDirection;
use flexvln::llm::structured;

fn options() -> Vec<MoveText> {
    [
        "Go forward to the table, facing toward the kitchen",
        "Turn left to the door",
        "Stop here",
    ]
    .iter()
    .enumerate()
    .map(|(i, t)| MoveText {
        to: format!("vp{i}"),
        direction: MoveDirection::GoForward,
        turn_deg: 0.0,
        distance_m: 1.0,
        text: t.to_string(),
    })
    .collect()
}

/// Every parser on one reply; none may panic (their `Result` is theirs to choose).
fn all_parsers(reply: &str) {
    let _ = planner::parse(reply, true);
    let _ = planner::parse(reply, false);
    let _ = planner::parse_direction(reply);
    let _ = planner::check_action_space(reply);
    let _ = planner::clauses(reply);
    let _ = verifier::parse(reply);
    let _ = arbiter::parse(reply, &options());
    let _ = arbiter::parse(reply, &[]);
    let _ = locator::parse(reply);
    let _ = position::parse(reply);
    let _ = vlm::parse_descriptions(reply);
    let _ = structured::json_object(reply);
    let _ = text::tokens(reply);
    let _ = text::clauses(reply);
    let _ = text::directions(&text::tokens(reply));
    let steps = vec![
        (reply.to_string(), reply.to_string()),
        ("go to".into(), reply.to_string()),
    ];
    let _ = planner::render_steps(&steps);
}

/// Labels the parsers look for, each possibly cut, cased or followed by odd text.
const LABELS: [&str; 16] = [
    "Thought",
    "Direction",
    "Guidance",
    "Feasible",
    "Reason",
    "Target",
    "Position",
    "Front",
    "Right",
    "Back",
    "Left",
    "Answer",
    "Option",
    "Finished!",
    "```json",
    "{\"",
];

fn line() -> impl Strategy<Value = String> {
    (
        prop::sample::select(LABELS.to_vec()),
        0usize..10,
        prop::sample::select(vec![":", "：", "**:", " : ", "", "*", "😀", "目"]),
        any::<String>(),
    )
        .prop_map(|(label, cut, colon, rest)| {
            let mut l: String = label
                .chars()
                .take(label.chars().count().saturating_sub(cut % 3))
                .collect();
            if cut % 2 == 1 {
                l = l.to_uppercase();
            }
            format!("{l}{colon}{rest}")
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn no_arbitrary_string_panics_a_parser(s in any::<String>()) {
        all_parsers(&s);
    }

    #[test]
    fn no_labelled_reply_panics_a_parser(lines in prop::collection::vec(line(), 0..8)) {
        all_parsers(&lines.join("\n"));
    }

    #[test]
    fn no_reply_in_other_scripts_panics_a_parser(
        s in "[\\p{Han}\\p{Hiragana}\\p{Cyrillic}\\p{Arabic}：😀🚪 a-zA-Z:*.,\n{}\"]{0,60}"
    ) {
        all_parsers(&s);
    }

    #[test]
    fn strip_label_never_slices_inside_a_character(s in any::<String>(), label in "[a-zA-Z]{0,10}") {
        if let Some(rest) = structured::strip_label(&s, &label) {
            prop_assert!(s.ends_with(rest));
            prop_assert!(s[..label.len()].eq_ignore_ascii_case(&label));
        }
    }
}

#[test]
fn the_known_cases_parse_or_fail_without_panicking() {
    // Lines whose 6th or 8th byte falls inside a character: `l[..6]` / `l[..8]` panicked.
    for reply in [
        "abc目标: 桌子",
        "Targ目et: x",
        "posit😀ion: kitchen",
        "Posi位置: 厨房",
        "Fron前t: a wall",
        "目标：桌子",
        "位置：厨房",
        "前面：一个房间\n右边：门\n后面：墙\n左边：窗",
        "😀😀😀",
        "Guidance：去厨房",
        "Feasible：是\nReason：可以",
        "Ｔａｒｇｅｔ：桌子",
        "A）",
        "**目**",
    ] {
        all_parsers(reply);
    }
    // Non-ASCII after a proper label is kept as it is.
    assert_eq!(locator::parse("Target: 桌子").unwrap(), "桌子");
    assert_eq!(position::parse("Position: 厨房 😀").unwrap(), "厨房 😀");
    let views = vlm::parse_descriptions("Front: 红墙\nRight: 绿墙\nBack: 蓝墙\nLeft: 黄墙").unwrap();
    assert_eq!(views[0], "红墙");
}

//! Rule-based replies to NavGPT's prompts, for dry runs and measurements against the mock
//! endpoint (`flexvln llm mock-server --flexvln`, which answers FlexVLN's prompts too). The
//! prompts are recognised by their system message:
//!
//! - the ReAct step: `stop` once the scratchpad holds [`STOP_AFTER`] actions, else the
//!   navigable viewpoint not visited yet (not named by an earlier `Action:`) in the
//!   direction with the most objects, the smallest turn first; `stop` where none is left;
//! - the history summariser: the previous history's last sentences and the action taken.
//!
//! A request with a reply schema gets the same answer as the schema's JSON object. Like
//! FlexVLN's scripted replies it plans nothing well: it exists so that the agent runs at
//! full scale with a realistic number of calls and tokens, without a model.

use serde_json::{json, Value};

/// Moves after which the scripted agent stops.
pub const STOP_AFTER: usize = 6;

const STEP_MARK: &str = "one navigable viewpoint per step";
const SUMMARY_MARK: &str = "You keep the navigation history";

fn message(body: &Value, i: usize) -> String {
    let c = &body["messages"][i]["content"];
    c.as_str().map(str::to_string).unwrap_or_default()
}

/// The reply to a NavGPT prompt; `None` for any other prompt.
pub fn reply(body: &Value) -> Option<String> {
    let system = message(body, 0);
    let user = message(body, 1);
    let json = crate::agents::flexvln::scripted::wants_json(body);
    if system.contains(STEP_MARK) {
        let (thought, action) = step(&user);
        return Some(if json {
            json!({"thought": thought, "action": action}).to_string()
        } else {
            format!("Thought: {thought}\nAction: {action}")
        });
    }
    if system.contains(SUMMARY_MARK) {
        let history = summarise(&user);
        return Some(if json {
            json!({"history": history}).to_string()
        } else {
            format!("History: {history}")
        });
    }
    None
}

/// The ids between quotes in `text` (`'id'`).
fn quoted(text: &str) -> Vec<&str> {
    text.split('\'').skip(1).step_by(2).filter(|s| !s.is_empty()).collect()
}

fn step(user: &str) -> (String, String) {
    // Where the agent has been: the start and every earlier action.
    let mut visited: Vec<&str> = Vec::new();
    for line in user.lines() {
        if let Some(a) = line.strip_prefix("Action: ") {
            visited.push(a.trim());
        }
        if let Some(rest) = line.strip_prefix("Navigation started at viewpoint ") {
            visited.extend(quoted(rest).into_iter().take(1));
        }
    }
    let moves = user.lines().filter(|l| l.starts_with("Action: ")).count();
    if moves >= STOP_AFTER {
        return (
            "I have followed the instruction far enough; this should be the destination.".into(),
            "stop".into(),
        );
    }
    // The current observation: the last `Viewpoint '...'` block.
    // The current observation: the last `Viewpoint '<id>'.` block (the history writes
    // `viewpoint` in lower case).
    let current = user
        .rfind("Viewpoint '")
        .map(|i| &user[i + "Viewpoint ".len()..])
        .unwrap_or(user);
    if let Some(here) = quoted(current).first() {
        visited.push(here);
    }
    let mut best: Option<(usize, &str, String)> = None;
    for line in current.lines() {
        let Some((dir, rest)) = line.split_once(" (") else {
            continue;
        };
        if !matches!(dir, "Front" | "Right" | "Back" | "Left") {
            continue;
        }
        let objects: Vec<&str> = rest
            .split("Objects in 3m: ")
            .nth(1)
            .and_then(|r| r.split('.').next())
            .filter(|o| *o != "none")
            .map(|o| o.split(", ").collect())
            .unwrap_or_default();
        let navigable = rest.split("Navigable viewpoints: ").nth(1).unwrap_or("");
        for id in quoted(navigable) {
            if visited.contains(&id) {
                continue;
            }
            let better = best.as_ref().is_none_or(|(n, _, _)| objects.len() > *n);
            if better {
                let what = objects
                    .first()
                    .map(|o| format!("the {o}"))
                    .unwrap_or_else(|| "the way on".into());
                best = Some((objects.len(), dir, format!("{id}|{what}")));
            }
            // Candidates are listed by turn: the first unvisited one of a direction is its best.
            break;
        }
    }
    match best {
        Some((_, dir, pick)) => {
            let (id, what) = pick.split_once('|').unwrap_or((&pick, ""));
            (
                format!("{dir} there is {what}, which may lead to the destination; I will go that way."),
                id.to_string(),
            )
        }
        None => (
            "Every navigable viewpoint here has been visited; I stop here.".into(),
            "stop".into(),
        ),
    }
}

fn summarise(user: &str) -> String {
    let after = |label: &str| {
        user.lines()
            .find_map(|l| l.strip_prefix(label))
            .map(str::trim)
            .unwrap_or("")
            .to_string()
    };
    let history = after("History so far:");
    let action = after("Action just taken:");
    // The last two sentences of the history, then the action.
    let sentences: Vec<&str> = history.split_inclusive(". ").collect();
    let keep = sentences[sentences.len().saturating_sub(2)..].concat();
    format!("{} {action}", keep.trim()).trim().to_string()
}

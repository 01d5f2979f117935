//! A rule-based stand-in for the LLMs of the pipeline, for dry runs and benchmarks against
//! the mock endpoint (`flexvln llm mock-server --flexvln`). It recognises each prompt of
//! `prompts/` by its system message and answers in the required format:
//!
//! - planner: `Finished!` once the history holds four moves, else the view with the most
//!   objects and `Go to the {its first object} and stop.`;
//! - verifier: feasible; arbiter: option A; locator: the instruction's last word;
//! - position: `a room with the {first object}`.
//!
//! It plans nothing well; it exists so that the whole pipeline can be exercised at full
//! scale with realistic call counts, without a model.

use serde_json::Value;

fn message(body: &Value, i: usize) -> String {
    let c = &body["messages"][i]["content"];
    c.as_str().map(str::to_string).unwrap_or_default()
}

/// The reply to one chat request body.
pub fn reply(body: &Value) -> String {
    let system = message(body, 0);
    let user = message(body, 1);
    if system.contains("candidate actions") {
        return "A".into();
    }
    if system.contains("You are a navigation agent") {
        let history = user.split("Navigation History:").nth(1).unwrap_or("").split("Current Observation:").next().unwrap_or("");
        let moves = history.lines().filter(|l| l.trim_start().chars().next().is_some_and(|c| c.is_ascii_digit())).count();
        if moves >= 4 {
            return "Thought: I have explored enough.\nFinished!".into();
        }
        let mut best = ("Front", Vec::<String>::new());
        for dir in ["Front", "Right", "Back", "Left"] {
            let objects: Vec<String> = user
                .split(&format!("{dir}: "))
                .nth(1)
                .and_then(|r| r.split("Objects in 3m: ").nth(1))
                .map(|r| r.split('.').next().unwrap_or(""))
                .filter(|s| *s != "none")
                .map(|s| s.split(", ").map(str::to_string).collect())
                .unwrap_or_default();
            if objects.len() > best.1.len() {
                best = (dir, objects);
            }
        }
        let target = best.1.first().cloned().unwrap_or_else(|| "next room".into());
        return format!("Thought: the {target} looks promising.\nDirection: {}\nGuidance: Go to the {target} and stop.", best.0);
    }
    if system.contains("navigation guidance can be carried out") {
        return "Feasible: Yes\nReason: the way looks open.".into();
    }
    if system.contains("extract the target object") {
        let word = user.split_whitespace().last().unwrap_or("object").trim_matches(|c: char| !c.is_alphanumeric());
        return format!("Target: {word}");
    }
    if system.contains("kind of place") {
        let first = user.split("Objects in 3m: ").nth(1).and_then(|r| r.split(['.', ',']).next()).filter(|s| *s != "none").unwrap_or("walls");
        return format!("Position: a room with the {first}");
    }
    "I do not understand the request.".into()
}

//! A rule-based stand-in for the LLMs of the pipeline, for dry runs and benchmarks against
//! the mock endpoint (`flexvln llm mock-server --flexvln`). It recognises each prompt of
//! `prompts/` by its system message and answers in the required format:
//!
//! - planner: `Finished!` once the history holds four moves, else the view with the most
//!   objects and `Go to the {its first object} and stop.`;
//! - verifier: feasible; arbiter: option A; locator: the instruction's last word;
//! - position: `a room with the {first object}`.
//!
//! A request that carries a reply schema (`response_format` of type `json_schema`, or vLLM's
//! `guided_json`) gets the same answer as the JSON object of that role's schema
//! (`{"thought", "plan": {"direction", "guidance": [{"action", "target"}]}}`, `{"feasible",
//! "reason"}`, `{"answer"}`, `{"target"}`, `{"position"}`).
//!
//! It plans nothing well; it exists so that the whole pipeline can be exercised at full
//! scale with realistic call counts, without a model.

use serde_json::{json, Value};

fn message(body: &Value, i: usize) -> String {
    let c = &body["messages"][i]["content"];
    c.as_str().map(str::to_string).unwrap_or_default()
}

/// Whether the request asks for a reply that follows a JSON schema.
pub fn wants_json(body: &Value) -> bool {
    body["response_format"]["type"] == "json_schema" || body.get("guided_json").is_some_and(Value::is_object)
}

/// The reply to one chat request body.
pub fn reply(body: &Value) -> String {
    let text = free_text(body);
    if wants_json(body) {
        as_json(&text).to_string()
    } else {
        text
    }
}

/// A free-text answer rewritten as the JSON object of its role's schema.
fn as_json(text: &str) -> Value {
    let after = |label: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(label))
            .map(str::trim)
            .unwrap_or("")
            .to_string()
    };
    if text.contains("Finished!") {
        return json!({"thought": after("Thought:"), "plan": {"finished": true}});
    }
    if text.starts_with("Thought:") {
        // `Go to the X and stop.` → two steps.
        let target = after("Guidance:")
            .trim_start_matches("Go to ")
            .trim_end_matches(" and stop.")
            .to_string();
        return json!({"thought": after("Thought:"), "plan": {"direction": after("Direction:"),
            "guidance": [{"action": "go to", "target": target}, {"action": "stop", "target": ""}]}});
    }
    if text.starts_with("Feasible:") {
        return json!({"feasible": after("Feasible:") == "Yes", "reason": after("Reason:")});
    }
    if let Some(t) = text.strip_prefix("Target: ") {
        return json!({"target": t});
    }
    if let Some(p) = text.strip_prefix("Position: ") {
        return json!({"position": p});
    }
    if text.len() == 1 {
        return json!({"answer": text});
    }
    json!({"error": text})
}

fn free_text(body: &Value) -> String {
    let system = message(body, 0);
    let user = message(body, 1);
    if system.contains("candidate actions") {
        return "A".into();
    }
    if system.contains("You are a navigation agent") {
        let history = user
            .split("Navigation History:")
            .nth(1)
            .unwrap_or("")
            .split("Current Observation:")
            .next()
            .unwrap_or("");
        let moves = history
            .lines()
            .filter(|l| l.trim_start().chars().next().is_some_and(|c| c.is_ascii_digit()))
            .count();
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
        return format!(
            "Thought: the {target} looks promising.\nDirection: {}\nGuidance: Go to the {target} and stop.",
            best.0
        );
    }
    if system.contains("navigation guidance can be carried out") {
        return "Feasible: Yes\nReason: the way looks open.".into();
    }
    if system.contains("extract the target object") {
        let word = user
            .split_whitespace()
            .last()
            .unwrap_or("object")
            .trim_matches(|c: char| !c.is_alphanumeric());
        return format!("Target: {word}");
    }
    if system.contains("kind of place") {
        let first = user
            .split("Objects in 3m: ")
            .nth(1)
            .and_then(|r| r.split(['.', ',']).next())
            .filter(|s| *s != "none")
            .unwrap_or("walls");
        return format!("Position: a room with the {first}");
    }
    "I do not understand the request.".into()
}

//! Step 3: the feasibility verdict. The reply is `Feasible: Yes|No` and `Reason: …`
//! (labels case-insensitive, Markdown bold allowed), or in structured-output mode the JSON
//! object of [`schema`], `{"feasible": bool, "reason": str}`.

use serde::Serialize;

use crate::llm::structured::{self, ReplySchema};

/// The reply schema of structured mode.
pub fn schema() -> ReplySchema {
    ReplySchema::new(
        "verdict",
        structured::object(&[
            ("feasible", serde_json::json!({"type": "boolean"})),
            ("reason", structured::string(100)),
        ]),
    )
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub feasible: bool,
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected `Feasible: Yes` or `Feasible: No` (and a `Reason:` line): {0}")]
pub struct VerdictError(pub String);

pub fn parse(reply: &str) -> Result<Verdict, VerdictError> {
    if let Some(obj) = structured::json_object(reply) {
        let m = obj.map_err(VerdictError)?;
        structured::only_fields(&m, &["feasible", "reason"]).map_err(VerdictError)?;
        let feasible = match m.get("feasible") {
            Some(serde_json::Value::Bool(b)) => *b,
            other => {
                return Err(VerdictError(format!(
                    "`feasible` must be true or false, found {}",
                    other.map(|v| v.to_string()).unwrap_or_else(|| "nothing".into())
                )))
            }
        };
        let reason = match m.get("reason") {
            None => String::new(),
            Some(_) => structured::field_str(&m, "reason")
                .map_err(VerdictError)?
                .trim()
                .to_string(),
        };
        return Ok(Verdict { feasible, reason });
    }
    let mut feasible = None;
    let mut reason = String::new();
    for line in reply.lines() {
        let l = line.trim().trim_matches('*').trim();
        let lower = l.to_ascii_lowercase();
        if let Some(rest) = lower.strip_prefix("feasible") {
            let rest = rest
                .trim_start_matches('*')
                .trim_start()
                .trim_start_matches(':')
                .trim()
                .trim_matches('*')
                .trim();
            feasible = match rest.split(|c: char| !c.is_ascii_alphabetic()).next().unwrap_or("") {
                "yes" | "true" | "feasible" => Some(true),
                "no" | "false" | "infeasible" => Some(false),
                _ => return Err(VerdictError(format!("`{l}`"))),
            };
        } else if lower.starts_with("reason") {
            reason = l[6..]
                .trim_start_matches('*')
                .trim_start()
                .trim_start_matches(':')
                .trim()
                .to_string();
        }
    }
    match feasible {
        Some(feasible) => Ok(Verdict { feasible, reason }),
        None => Err(VerdictError("no `Feasible:` line".into())),
    }
}

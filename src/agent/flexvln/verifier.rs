//! Step 3: the feasibility verdict. The reply is `Feasible: Yes|No` and `Reason: …`
//! (labels case-insensitive, Markdown bold allowed; a JSON object `{"feasible": bool,
//! "reason": str}` is accepted too, for structured-output mode).

use serde::Serialize;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub feasible: bool,
    pub reason: String,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected `Feasible: Yes` or `Feasible: No` (and a `Reason:` line): {0}")]
pub struct VerdictError(pub String);

pub fn parse(reply: &str) -> Result<Verdict, VerdictError> {
    if let Ok(v) = serde_json::from_str::<serde_json::Value>(reply.trim()) {
        if let Some(f) = v.get("feasible").and_then(|f| f.as_bool()) {
            let reason = v.get("reason").and_then(|r| r.as_str()).unwrap_or("").to_string();
            return Ok(Verdict { feasible: f, reason });
        }
    }
    let mut feasible = None;
    let mut reason = String::new();
    for line in reply.lines() {
        let l = line.trim().trim_matches('*').trim();
        let lower = l.to_ascii_lowercase();
        if let Some(rest) = lower.strip_prefix("feasible") {
            let rest = rest.trim_start_matches('*').trim_start().trim_start_matches(':').trim().trim_matches('*').trim();
            feasible = match rest.split(|c: char| !c.is_ascii_alphabetic()).next().unwrap_or("") {
                "yes" | "true" | "feasible" => Some(true),
                "no" | "false" | "infeasible" => Some(false),
                _ => return Err(VerdictError(format!("`{l}`"))),
            };
        } else if lower.starts_with("reason") {
            reason = l[6..].trim_start_matches('*').trim_start().trim_start_matches(':').trim().to_string();
        }
    }
    match feasible {
        Some(feasible) => Ok(Verdict { feasible, reason }),
        None => Err(VerdictError("no `Feasible:` line".into())),
    }
}

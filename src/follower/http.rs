//! The HTTP/JSON protocol between flexvln and a follower model served elsewhere — BEVBert,
//! GridMM or ScaleVLN on a GPU machine, or any model a user wraps in a small server.
//!
//! One session per episode; all bodies are JSON:
//!
//! | request                                  | body                                         | reply                           |
//! |------------------------------------------|----------------------------------------------|---------------------------------|
//! | `POST {base}/sessions`                   | [`StartSession`] `{episode, scan, viewpoint, heading}` | [`SessionStarted`] `{session}` |
//! | `PUT {base}/sessions/{id}/instruction`   | [`SetInstruction`] `{instruction}`           | `{}`                            |
//! | `POST {base}/sessions/{id}/step`         | [`StepRequest`] `{viewpoint, heading, moves, candidates: [{viewpoint, heading, elevation, distance}]}` | [`StepReply`] `{logits: [one per candidate], stop}` |
//! | `DELETE {base}/sessions/{id}`            | —                                            | `{}`                            |
//!
//! Headings and elevations are radians in the simulator convention (heading clockwise from
//! +y); `heading` of a candidate is absolute, `distance` metres. The instruction is every
//! guidance so far, joined (or the dataset instruction in follower-only runs); it is sent
//! again whenever it changes. A reply that is not JSON, or has a logit count different from
//! the candidate count, or a non-finite logit, fails the step with the server's URL named.
//!
//! [`serve`] (which also answers `GET {base}/sessions` with `{open}`) is a reference server that runs one of flexvln's own models behind the
//! protocol (`flexvln follower serve`); the tests use it, and it is a template for wrapping
//! another model.

use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::model::{FollowerModel, OnnxFollower};
use super::world::FollowerWorld;
use crate::agent::flexvln::follower::{Follower, FollowerInput, Proposal};
use crate::env::{NavGraph, NodeIx};

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StartSession {
    pub episode: String,
    pub scan: String,
    pub viewpoint: String,
    pub heading: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SessionStarted {
    pub session: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SetInstruction {
    pub instruction: String,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Candidate {
    pub viewpoint: String,
    pub heading: f64,
    pub elevation: f64,
    pub distance: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepRequest {
    pub viewpoint: String,
    pub heading: f64,
    /// Moves made since the instruction was last set.
    pub moves: usize,
    pub candidates: Vec<Candidate>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepReply {
    pub logits: Vec<f64>,
    pub stop: f64,
}

/// The candidates of a step, in graph order (the order of the logits).
pub fn candidates(g: &NavGraph, current: NodeIx) -> Vec<Candidate> {
    g.neighbours(current)
        .iter()
        .map(|&(n, d)| Candidate { viewpoint: g.id(n).to_string(), heading: g.heading(current, n), elevation: g.elevation(current, n), distance: d })
        .collect()
}

/// Check a step reply against the request.
pub fn check_reply(url: &str, req: &StepRequest, reply: &StepReply) -> Result<(), String> {
    if reply.logits.len() != req.candidates.len() {
        return Err(format!("follower {url}: step reply has {} logits for {} candidates (expected one per candidate, in request order)", reply.logits.len(), req.candidates.len()));
    }
    if let Some(i) = reply.logits.iter().position(|l| !l.is_finite()) {
        return Err(format!("follower {url}: step reply: logits[{i}] is not a finite number"));
    }
    if !reply.stop.is_finite() {
        return Err(format!("follower {url}: step reply: `stop` is not a finite number"));
    }
    Ok(())
}

/// An error with its causes (reqwest's own message omits them).
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// The client side: one remote session per episode.
pub struct HttpFollowerClient {
    base: String,
    client: reqwest::Client,
    sessions: Mutex<HashMap<String, (String, String)>>,
}

impl HttpFollowerClient {
    /// `base` is the server URL (`http://host:port/prefix`); `timeout` bounds each request.
    pub fn new(base: &str, timeout: Duration) -> Result<HttpFollowerClient, String> {
        let client = reqwest::Client::builder().timeout(timeout).build().map_err(|e| format!("follower {base}: {e}"))?;
        Ok(HttpFollowerClient { base: base.trim_end_matches('/').to_string(), client, sessions: Mutex::new(HashMap::new()) })
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    async fn call<B: Serialize, R: serde::de::DeserializeOwned>(&self, method: reqwest::Method, path: &str, body: Option<&B>) -> Result<R, String> {
        let url = format!("{}{path}", self.base);
        let mut last = String::new();
        for attempt in 0..3u64 {
            let mut req = self.client.request(method.clone(), &url);
            req = match body {
                Some(b) => req.json(b),
                // DELETE carries `{}` with its length: without a Content-Length, some servers
                // (tiny_http among them) read the body to the end of a kept-alive connection
                // and so swallow the next request sent on it.
                None => req.json(&serde_json::json!({})),
            };
            match req.send().await {
                Ok(resp) => {
                    let status = resp.status();
                    let bytes = resp.bytes().await.map_err(|e| format!("follower {url}: reading the reply: {e}"))?;
                    if !status.is_success() {
                        return Err(format!("follower {url}: HTTP {status}: {}", String::from_utf8_lossy(&bytes[..bytes.len().min(300)])));
                    }
                    return serde_json::from_slice(&bytes).map_err(|e| format!("follower {url}: reply is not the expected JSON ({e}): {}", String::from_utf8_lossy(&bytes[..bytes.len().min(300)])));
                }
                // A refused connection (a server restarting) or one the server closed while
                // idle (a pooled keep-alive connection) is tried again; timeouts are not.
                Err(e) if (e.is_connect() || (e.is_request() && !e.is_timeout())) && attempt < 2 => {
                    last = error_chain(&e);
                    tokio::time::sleep(Duration::from_millis(100 * (attempt + 1))).await;
                }
                Err(e) => return Err(format!("follower {url}: {}", error_chain(&e))),
            }
        }
        Err(format!("follower {url}: {last}"))
    }

    /// One step of `episode`: opens the session and (re)sends the instruction as needed.
    pub async fn step(&self, episode: &str, scan: &str, g: &NavGraph, start: NodeIx, current: NodeIx, heading: f64, instruction: &str, moves: usize) -> Result<Proposal, String> {
        let known = self.sessions.lock().unwrap_or_else(|p| p.into_inner()).get(episode).cloned();
        let (session, sent) = match known {
            Some(s) => s,
            None => {
                let start = StartSession { episode: episode.to_string(), scan: scan.to_string(), viewpoint: g.id(start).to_string(), heading };
                let r: SessionStarted = self.call(reqwest::Method::POST, "/sessions", Some(&start)).await?;
                (r.session, String::new())
            }
        };
        if sent != instruction {
            let _: serde_json::Value = self.call(reqwest::Method::PUT, &format!("/sessions/{session}/instruction"), Some(&SetInstruction { instruction: instruction.to_string() })).await?;
        }
        self.sessions.lock().unwrap_or_else(|p| p.into_inner()).insert(episode.to_string(), (session.clone(), instruction.to_string()));
        let req = StepRequest { viewpoint: g.id(current).to_string(), heading, moves, candidates: candidates(g, current) };
        let reply: StepReply = self.call(reqwest::Method::POST, &format!("/sessions/{session}/step"), Some(&req)).await?;
        check_reply(&self.base, &req, &reply)?;
        Ok(Proposal { candidates: g.neighbours(current).iter().map(|&(n, _)| n).collect(), logits: reply.logits, stop: reply.stop })
    }

    /// Close `episode`'s session, if one was opened.
    pub async fn end(&self, episode: &str) -> Result<(), String> {
        let known = self.sessions.lock().unwrap_or_else(|p| p.into_inner()).remove(episode);
        if let Some((session, _)) = known {
            let _: serde_json::Value = self.call::<(), _>(reqwest::Method::DELETE, &format!("/sessions/{session}"), None).await?;
        }
        Ok(())
    }

    /// Sessions open now (for tests and the end-of-run check).
    pub fn open_sessions(&self) -> usize {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner()).len()
    }
}

// ---------------------------------------------------------------------------------------
// The reference server.

struct ServerSession {
    scan: String,
    trajectory: Vec<NodeIx>,
    instruction: String,
}

/// Serve `model` behind the protocol on `listener` until the process ends. Sessions are
/// kept in memory; a step's viewpoint is appended to the session's trajectory when it moved.
pub fn serve(server: tiny_http::Server, model: FollowerModel, world: Arc<FollowerWorld>, graphs: Arc<HashMap<String, Arc<NavGraph>>>) {
    let name = model.meta.name.clone();
    let mut follower = OnnxFollower::new(name, model, world);
    let mut sessions: HashMap<String, ServerSession> = HashMap::new();
    let mut next_id = 0u64;
    for mut req in server.incoming_requests() {
        let mut body = String::new();
        // Only POST and PUT carry a body; reading one elsewhere could wait for the client.
        let has_body = matches!(req.method(), tiny_http::Method::Post | tiny_http::Method::Put);
        let read = if has_body { std::io::Read::read_to_string(req.as_reader(), &mut body).map(|_| ()) } else { Ok(()) };
        let reply = match read {
            Err(e) => Err((400, format!("reading the body: {e}"))),
            Ok(_) => route(req.method(), req.url(), &body, &mut sessions, &mut next_id, &mut follower, &graphs),
        };
        let (code, text) = match reply {
            Ok(v) => (200, v.to_string()),
            Err((code, message)) => (code, serde_json::json!({ "error": message }).to_string()),
        };
        let header = tiny_http::Header::from_bytes("Content-Type", "application/json").expect("static header");
        let _ = req.respond(tiny_http::Response::from_string(text).with_status_code(code).with_header(header));
    }
}

fn route(
    method: &tiny_http::Method,
    url: &str,
    body: &str,
    sessions: &mut HashMap<String, ServerSession>,
    next_id: &mut u64,
    follower: &mut OnnxFollower,
    graphs: &HashMap<String, Arc<NavGraph>>,
) -> Result<serde_json::Value, (u16, String)> {
    use tiny_http::Method;
    let parts: Vec<&str> = url.trim_matches('/').split('/').collect();
    let parse = |what: &str| -> Result<serde_json::Value, (u16, String)> { serde_json::from_str(body).map_err(|e| (400, format!("{what}: {e}"))) };
    match (method, parts.as_slice()) {
        (Method::Post, ["sessions"]) => {
            let s: StartSession = serde_json::from_value(parse("session start")?).map_err(|e| (400, format!("session start: {e}")))?;
            let g = graphs.get(&s.scan).ok_or((404, format!("unknown scan {}", s.scan)))?;
            let start = g.ix(&s.viewpoint).ok_or((404, format!("viewpoint {} is not in scan {}", s.viewpoint, s.scan)))?;
            *next_id += 1;
            let id = format!("s{next_id}");
            sessions.insert(id.clone(), ServerSession { scan: s.scan, trajectory: vec![start], instruction: String::new() });
            Ok(serde_json::json!({ "session": id }))
        }
        (Method::Put, ["sessions", id, "instruction"]) => {
            let s: SetInstruction = serde_json::from_value(parse("instruction")?).map_err(|e| (400, format!("instruction: {e}")))?;
            let sess = sessions.get_mut(*id).ok_or((404, format!("no session {id}")))?;
            sess.instruction = s.instruction;
            Ok(serde_json::json!({}))
        }
        (Method::Post, ["sessions", id, "step"]) => {
            let s: StepRequest = serde_json::from_value(parse("step")?).map_err(|e| (400, format!("step: {e}")))?;
            let sess = sessions.get_mut(*id).ok_or((404, format!("no session {id}")))?;
            let g = &graphs[&sess.scan];
            let cur = g.ix(&s.viewpoint).ok_or((404, format!("viewpoint {} is not in scan {}", s.viewpoint, sess.scan)))?;
            if sess.trajectory.last() != Some(&cur) {
                sess.trajectory.push(cur);
            }
            let nothing = |_: NodeIx| Vec::new();
            let input = FollowerInput { scan: &sess.scan, graph: g, current: cur, heading: s.heading, guidance: &sess.instruction, moves: s.moves, visited: &sess.trajectory, objects_at: &nothing };
            let p = follower.propose(&input).map_err(|e| (500, e))?;
            // Reply in the request's candidate order.
            let logits: Vec<f64> = s
                .candidates
                .iter()
                .map(|c| g.ix(&c.viewpoint).and_then(|n| p.candidates.iter().position(|&x| x == n)).map(|i| p.logits[i]).unwrap_or(f64::MIN / 4.0))
                .collect();
            Ok(serde_json::json!({ "logits": logits, "stop": p.stop }))
        }
        (Method::Get, ["sessions"]) => Ok(serde_json::json!({ "open": sessions.len() })),
        (Method::Delete, ["sessions", id]) => {
            sessions.remove(*id).ok_or((404, format!("no session {id}")))?;
            Ok(serde_json::json!({}))
        }
        _ => Err((404, format!("no route {method} {url}"))),
    }
}

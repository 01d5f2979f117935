//! The HTTP/JSON protocol between flexvln and a follower model served elsewhere — BEVBert,
//! GridMM or ScaleVLN on a GPU machine, or any model a user wraps in a small server.
//!
//! One session per episode; all bodies are JSON:
//!
//! | request                                  | body                                         | reply                           |
//! |------------------------------------------|----------------------------------------------|---------------------------------|
//! | `POST {base}/sessions`                   | [`StartSession`] `{episode, scan, viewpoint, heading}` | [`SessionStarted`] `{session}` |
//! | `PUT {base}/sessions/{id}/instruction`   | [`SetInstruction`] `{instruction, start, reset_map, kind}` | `{}`              |
//! | `POST {base}/sessions/{id}/step`         | [`StepRequest`] `{viewpoint, heading, moves, candidates: [{viewpoint, heading, elevation, distance}]}` | [`StepReply`] `{logits: [one per candidate], stop}` |
//! | `DELETE {base}/sessions/{id}`            | —                                            | `{}`                            |
//!
//! Headings and elevations are radians in the simulator convention (heading clockwise from
//! +y); `heading` of a candidate is absolute, `distance` metres. The instruction is every
//! guidance so far, joined (or the dataset instruction in follower-only runs); it is sent
//! at each new guidance, with `start`, where the guidance to execute now begins in it (in
//! characters: Unicode code points, Python's `str` indices), and `reset_map`: true when the
//! experiment does not keep the map across guidances (`follower.keep_map = false`), so the
//! server forgets the trajectory it has seen and starts a new map at the next step's
//! viewpoint; and `kind`: `"instruction"` for a dataset's whole instruction (follower-only
//! runs), `"guidance"` for the planner's. All three may be left out (`0`, `false` and
//! `"guidance"`: what a client before them meant), and a server that does not know them may
//! ignore them. A reply that is not JSON, or has a
//! logit count different from the candidate count, or a non-finite logit, fails the step
//! with the server's URL named.
//!
//! [`serve`] is a reference server that runs one of flexvln's own models behind the protocol
//! (`flexvln follower serve`); the tests use it, and it is a template for wrapping another
//! model. It also answers `GET {base}/sessions` with `{open, sessions: [ids]}` and
//! `GET {base}/sessions/{id}` with what it keeps of a session ([`SessionState`]).

use dashmap::DashMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::ensemble::{Follower, FollowerInput, Proposal};
use super::features::TextKind;
use super::model::{FollowerModel, OnnxFollower};
use super::world::FollowerWorld;
use crate::env::{NavGraph, NodeIx};
use crate::llm::gateway::error_chain;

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
    /// Every guidance so far, joined (or one instruction).
    pub instruction: String,
    /// Where the guidance to execute now begins in `instruction`, in characters (Unicode
    /// code points); 0, the default, is the whole text.
    #[serde(default)]
    pub start: usize,
    /// Forget the trajectory (the map) before this guidance: the experiment does not keep
    /// the map across guidances. Default false.
    #[serde(default)]
    pub reset_map: bool,
    /// A dataset's whole instruction or the planner's guidance (the default).
    #[serde(default)]
    pub kind: TextKind,
}

/// What the reference server keeps of a session (`GET {base}/sessions/{id}`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SessionState {
    pub scan: String,
    /// The viewpoints of its map, oldest first.
    pub trajectory: Vec<String>,
    pub instruction: String,
    /// In characters, as sent.
    pub start: usize,
    pub kind: TextKind,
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
        .map(|&(n, d)| Candidate {
            viewpoint: g.id(n).to_string(),
            heading: g.heading(current, n),
            elevation: g.elevation(current, n),
            distance: d,
        })
        .collect()
}

/// Check a step reply against the request.
pub fn check_reply(url: &str, req: &StepRequest, reply: &StepReply) -> Result<(), String> {
    if reply.logits.len() != req.candidates.len() {
        return Err(format!(
            "follower {url}: step reply has {} logits for {} candidates (expected one per candidate, in request order)",
            reply.logits.len(),
            req.candidates.len()
        ));
    }
    if let Some(i) = reply.logits.iter().position(|l| !l.is_finite()) {
        return Err(format!(
            "follower {url}: step reply: logits[{i}] is not a finite number"
        ));
    }
    if !reply.stop.is_finite() {
        return Err(format!("follower {url}: step reply: `stop` is not a finite number"));
    }
    Ok(())
}

/// Where one step of an episode stands, as the client sends it.
#[derive(Clone, Copy)]
pub struct StepAt<'a> {
    pub scan: &'a str,
    pub graph: &'a NavGraph,
    /// The episode's first viewpoint (sent when the session opens).
    pub start: NodeIx,
    pub current: NodeIx,
    pub heading: f64,
    /// Every guidance so far, joined (sent at each new guidance).
    pub instruction: &'a str,
    /// Byte offset in `instruction` where the current guidance begins.
    pub guidance_start: usize,
    /// A dataset instruction or the planner's guidance.
    pub kind: TextKind,
    /// Which guidance of the episode this is (0, 1, ...).
    pub guidance_index: usize,
    /// Whether the map is kept across guidances; if not, a new guidance resets it.
    pub keep_map: bool,
    /// Moves already made for the current guidance.
    pub moves: usize,
}

/// What the client last told a session.
#[derive(Debug, Clone)]
struct Sent {
    session: String,
    /// `None` until the first instruction: index, text, start, kind.
    guidance: Option<(usize, String, usize, TextKind)>,
}

/// The client side: one remote session per episode.
pub struct HttpFollowerClient {
    base: String,
    client: reqwest::Client,
    /// Episode → what the session was last told. A guard of this map is never held across
    /// an `.await`: each access is one statement.
    sessions: DashMap<String, Sent>,
}

impl HttpFollowerClient {
    /// `base` is the server URL (`http://host:port/prefix`); `timeout` bounds each request.
    pub fn new(base: &str, timeout: Duration) -> Result<HttpFollowerClient, String> {
        let client = reqwest::Client::builder()
            .timeout(timeout)
            .build()
            .map_err(|e| format!("follower {base}: {e}"))?;
        Ok(HttpFollowerClient {
            base: base.trim_end_matches('/').to_string(),
            client,
            sessions: DashMap::new(),
        })
    }

    pub fn base(&self) -> &str {
        &self.base
    }

    async fn call<B: Serialize, R: serde::de::DeserializeOwned>(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&B>,
    ) -> Result<R, String> {
        let url = format!("{}{path}", self.base);
        let mut last = String::new();
        for attempt in 0..3u64 {
            let mut req = self.client.request(method.clone(), &url);
            req = match body {
                Some(b) => req.json(b),
                // DELETE carries `{}` with its length too, so a server that reads a body
                // from every request finds one and never waits for more.
                None => req.json(&serde_json::json!({})),
            };
            match req.send().await {
                Ok(resp) => {
                    let status = resp.status();
                    let bytes = resp
                        .bytes()
                        .await
                        .map_err(|e| format!("follower {url}: reading the reply: {e}"))?;
                    if !status.is_success() {
                        return Err(format!(
                            "follower {url}: HTTP {status}: {}",
                            String::from_utf8_lossy(&bytes[..bytes.len().min(300)])
                        ));
                    }
                    return serde_json::from_slice(&bytes).map_err(|e| {
                        format!(
                            "follower {url}: reply is not the expected JSON ({e}): {}",
                            String::from_utf8_lossy(&bytes[..bytes.len().min(300)])
                        )
                    });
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
    pub async fn step(&self, episode: &str, at: &StepAt<'_>) -> Result<Proposal, String> {
        let StepAt {
            scan,
            graph: g,
            start,
            current,
            heading,
            instruction,
            guidance_start,
            kind,
            guidance_index,
            keep_map,
            moves,
        } = *at;
        let known = self.sessions.get(episode).map(|s| s.clone());
        let mut sent = match known {
            Some(s) => s,
            None => {
                let start = StartSession {
                    episode: episode.to_string(),
                    scan: scan.to_string(),
                    viewpoint: g.id(start).to_string(),
                    heading,
                };
                let r: SessionStarted = self.call(reqwest::Method::POST, "/sessions", Some(&start)).await?;
                Sent {
                    session: r.session,
                    guidance: None,
                }
            }
        };
        let session = sent.session.clone();
        let new_guidance = sent.guidance.as_ref().is_none_or(|(i, ..)| *i != guidance_index);
        let changed = sent
            .guidance
            .as_ref()
            .is_none_or(|(_, text, start, k)| text != instruction || *start != guidance_start || *k != kind);
        if new_guidance || changed {
            let start = super::ensemble::current_guidance(instruction, guidance_start);
            let start = instruction[..instruction.len() - start.len()].chars().count();
            let _: serde_json::Value = self
                .call(
                    reqwest::Method::PUT,
                    &format!("/sessions/{session}/instruction"),
                    Some(&SetInstruction {
                        instruction: instruction.to_string(),
                        start,
                        reset_map: new_guidance && !keep_map,
                        kind,
                    }),
                )
                .await?;
            sent.guidance = Some((guidance_index, instruction.to_string(), guidance_start, kind));
        }
        self.sessions.insert(episode.to_string(), sent);
        let req = StepRequest {
            viewpoint: g.id(current).to_string(),
            heading,
            moves,
            candidates: candidates(g, current),
        };
        let reply: StepReply = self
            .call(reqwest::Method::POST, &format!("/sessions/{session}/step"), Some(&req))
            .await?;
        check_reply(&self.base, &req, &reply)?;
        Ok(Proposal {
            candidates: g.neighbours(current).iter().map(|&(n, _)| n).collect(),
            logits: reply.logits,
            stop: reply.stop,
        })
    }

    /// Close `episode`'s session, if one was opened.
    pub async fn end(&self, episode: &str) -> Result<(), String> {
        let known = self.sessions.remove(episode);
        if let Some((_, Sent { session, .. })) = known {
            let _: serde_json::Value = self
                .call::<(), _>(reqwest::Method::DELETE, &format!("/sessions/{session}"), None)
                .await?;
        }
        Ok(())
    }

    /// Sessions open now (for tests and the end-of-run check).
    pub fn open_sessions(&self) -> usize {
        self.sessions.len()
    }
}

// ---------------------------------------------------------------------------------------
// The reference server.

struct ServerSession {
    scan: String,
    trajectory: Vec<NodeIx>,
    instruction: String,
    /// Where the current guidance begins in `instruction`: bytes, and characters as sent.
    start: usize,
    start_chars: usize,
    kind: TextKind,
}

/// What the reference server keeps: the model and the open sessions.
struct ServerState {
    follower: OnnxFollower,
    sessions: HashMap<String, ServerSession>,
    next_id: u64,
}

/// Serve `model` behind the protocol on `listener` until the process ends. Sessions are
/// kept in memory; a step's viewpoint is appended to the session's trajectory when it moved
/// (or when the trajectory is empty: after a `reset_map`).
///
/// Each connection gets its own task (hyper's HTTP/1.1 server on a tokio runtime), so any
/// number of clients may keep connections alive at once. (The first version used tiny_http,
/// whose connection pool starts four threads and queues connections that arrive while they
/// are busy; a kept-alive connection holds its thread, so a burst of more clients than that
/// left the rest waiting until their requests timed out.) Requests are handled one at a
/// time behind a mutex: a step is a fraction of a millisecond of model time.
pub fn serve(
    listener: std::net::TcpListener,
    model: FollowerModel,
    world: Arc<FollowerWorld>,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
) -> std::io::Result<()> {
    let name = model.meta.name.clone();
    let state = Arc::new(Mutex::new(ServerState {
        follower: OnnxFollower::new(name, model, world),
        sessions: HashMap::new(),
        next_id: 0,
    }));
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async move {
        listener.set_nonblocking(true)?;
        let listener = tokio::net::TcpListener::from_std(listener)?;
        loop {
            let (stream, _) = match listener.accept().await {
                Ok(c) => c,
                // Out of file descriptors and the like: wait, then accept again.
                Err(e) => {
                    tracing::warn!("follower server: accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let _ = stream.set_nodelay(true);
            let (state, graphs) = (state.clone(), graphs.clone());
            tokio::spawn(async move {
                let service = hyper::service::service_fn(move |req| handle(req, state.clone(), graphs.clone()));
                // A client that goes away mid-request ends only its own connection.
                let _ = hyper::server::conn::http1::Builder::new()
                    .serve_connection(hyper_util::rt::TokioIo::new(stream), service)
                    .await;
            });
        }
    })
}

async fn handle(
    req: hyper::Request<hyper::body::Incoming>,
    state: Arc<Mutex<ServerState>>,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
) -> Result<hyper::Response<http_body_util::Full<bytes::Bytes>>, std::convert::Infallible> {
    use http_body_util::BodyExt;
    let (parts, body) = req.into_parts();
    let reply = match body.collect().await {
        Err(e) => Err((400, format!("reading the body: {e}"))),
        Ok(b) => {
            let body = String::from_utf8_lossy(&b.to_bytes()).into_owned();
            let mut st = state.lock().unwrap_or_else(|p| p.into_inner());
            let st = &mut *st;
            route(
                &parts.method,
                parts.uri.path(),
                &body,
                &mut st.sessions,
                &mut st.next_id,
                &mut st.follower,
                &graphs,
            )
        }
    };
    let (code, text) = match reply {
        Ok(v) => (200, v.to_string()),
        Err((code, message)) => (code, serde_json::json!({ "error": message }).to_string()),
    };
    let mut resp = hyper::Response::new(http_body_util::Full::new(bytes::Bytes::from(text)));
    *resp.status_mut() = hyper::StatusCode::from_u16(code).unwrap_or(hyper::StatusCode::INTERNAL_SERVER_ERROR);
    resp.headers_mut().insert(
        hyper::header::CONTENT_TYPE,
        hyper::header::HeaderValue::from_static("application/json"),
    );
    Ok(resp)
}

fn route(
    method: &hyper::Method,
    url: &str,
    body: &str,
    sessions: &mut HashMap<String, ServerSession>,
    next_id: &mut u64,
    follower: &mut OnnxFollower,
    graphs: &HashMap<String, Arc<NavGraph>>,
) -> Result<serde_json::Value, (u16, String)> {
    use hyper::Method;
    let parts: Vec<&str> = url.trim_matches('/').split('/').collect();
    let parse = |what: &str| -> Result<serde_json::Value, (u16, String)> {
        serde_json::from_str(body).map_err(|e| (400, format!("{what}: {e}")))
    };
    match (method, parts.as_slice()) {
        (&Method::POST, ["sessions"]) => {
            let s: StartSession =
                serde_json::from_value(parse("session start")?).map_err(|e| (400, format!("session start: {e}")))?;
            let g = graphs.get(&s.scan).ok_or((404, format!("unknown scan {}", s.scan)))?;
            let start = g
                .ix(&s.viewpoint)
                .ok_or((404, format!("viewpoint {} is not in scan {}", s.viewpoint, s.scan)))?;
            *next_id += 1;
            let id = format!("s{next_id}");
            sessions.insert(
                id.clone(),
                ServerSession {
                    scan: s.scan,
                    trajectory: vec![start],
                    instruction: String::new(),
                    start: 0,
                    start_chars: 0,
                    kind: TextKind::Guidance,
                },
            );
            Ok(serde_json::json!({ "session": id }))
        }
        (&Method::PUT, ["sessions", id, "instruction"]) => {
            let s: SetInstruction =
                serde_json::from_value(parse("instruction")?).map_err(|e| (400, format!("instruction: {e}")))?;
            let sess = sessions.get_mut(*id).ok_or((404, format!("no session {id}")))?;
            let chars = s.instruction.chars().count();
            if s.start > chars {
                return Err((
                    400,
                    format!(
                        "instruction: field `start`: {} is past the end of the instruction ({chars} characters)",
                        s.start
                    ),
                ));
            }
            sess.start = s
                .instruction
                .char_indices()
                .nth(s.start)
                .map(|(i, _)| i)
                .unwrap_or(s.instruction.len());
            sess.start_chars = s.start;
            sess.kind = s.kind;
            sess.instruction = s.instruction;
            if s.reset_map {
                // A new map from the next step's viewpoint on (follower.keep_map = false).
                sess.trajectory.clear();
            }
            Ok(serde_json::json!({}))
        }
        (&Method::POST, ["sessions", id, "step"]) => {
            let s: StepRequest = serde_json::from_value(parse("step")?).map_err(|e| (400, format!("step: {e}")))?;
            let sess = sessions.get_mut(*id).ok_or((404, format!("no session {id}")))?;
            let g = &graphs[&sess.scan];
            let cur = g
                .ix(&s.viewpoint)
                .ok_or((404, format!("viewpoint {} is not in scan {}", s.viewpoint, sess.scan)))?;
            if sess.trajectory.last() != Some(&cur) {
                sess.trajectory.push(cur);
            }

            let nothing = |_: NodeIx| Vec::new();
            let input = FollowerInput {
                scan: &sess.scan,
                graph: g,
                current: cur,
                heading: s.heading,
                guidance: &sess.instruction,
                guidance_start: sess.start,
                kind: sess.kind,
                moves: s.moves,
                visited: &sess.trajectory,
                objects_at: &nothing,
            };
            let p = follower.propose(&input).map_err(|e| (500, e))?;
            // Reply in the request's candidate order.
            let logits: Vec<f64> = s
                .candidates
                .iter()
                .map(|c| {
                    g.ix(&c.viewpoint)
                        .and_then(|n| p.candidates.iter().position(|&x| x == n))
                        .map(|i| p.logits[i])
                        .unwrap_or(f64::MIN / 4.0)
                })
                .collect();
            Ok(serde_json::json!({ "logits": logits, "stop": p.stop }))
        }
        (&Method::GET, ["sessions"]) => {
            let mut ids: Vec<&String> = sessions.keys().collect();
            ids.sort();
            Ok(serde_json::json!({ "open": sessions.len(), "sessions": ids }))
        }
        (&Method::GET, ["sessions", id]) => {
            let sess = sessions.get(*id).ok_or((404, format!("no session {id}")))?;
            let g = &graphs[&sess.scan];
            let state = SessionState {
                scan: sess.scan.clone(),
                trajectory: sess.trajectory.iter().map(|&n| g.id(n).to_string()).collect(),
                instruction: sess.instruction.clone(),
                start: sess.start_chars,
                kind: sess.kind,
            };
            serde_json::to_value(state).map_err(|e| (500, e.to_string()))
        }
        (&Method::DELETE, ["sessions", id]) => {
            sessions.remove(*id).ok_or((404, format!("no session {id}")))?;
            Ok(serde_json::json!({}))
        }
        _ => Err((404, format!("no route {method} {url}"))),
    }
}

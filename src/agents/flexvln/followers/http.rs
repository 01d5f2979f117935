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

use dashmap::DashMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::ensemble::{Follower, FollowerInput, Proposal};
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
    /// Every guidance so far, joined (re-sent when it changes).
    pub instruction: &'a str,
    /// Moves already made for the current guidance.
    pub moves: usize,
}

/// The client side: one remote session per episode.
pub struct HttpFollowerClient {
    base: String,
    client: reqwest::Client,
    /// Episode → (remote session, the instruction it holds). A guard of this map is never
    /// held across an `.await`: each access is one statement.
    sessions: DashMap<String, (String, String)>,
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
            moves,
        } = *at;
        let known = self.sessions.get(episode).map(|s| s.clone());
        let (session, sent) = match known {
            Some(s) => s,
            None => {
                let start = StartSession {
                    episode: episode.to_string(),
                    scan: scan.to_string(),
                    viewpoint: g.id(start).to_string(),
                    heading,
                };
                let r: SessionStarted = self.call(reqwest::Method::POST, "/sessions", Some(&start)).await?;
                (r.session, String::new())
            }
        };
        if sent != instruction {
            let _: serde_json::Value = self
                .call(
                    reqwest::Method::PUT,
                    &format!("/sessions/{session}/instruction"),
                    Some(&SetInstruction {
                        instruction: instruction.to_string(),
                    }),
                )
                .await?;
        }
        self.sessions
            .insert(episode.to_string(), (session.clone(), instruction.to_string()));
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
        if let Some((_, (session, _))) = known {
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
}

/// What the reference server keeps: the model and the open sessions.
struct ServerState {
    follower: OnnxFollower,
    sessions: HashMap<String, ServerSession>,
    next_id: u64,
}

/// Serve `model` behind the protocol on `listener` until the process ends. Sessions are
/// kept in memory; a step's viewpoint is appended to the session's trajectory when it moved.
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
                },
            );
            Ok(serde_json::json!({ "session": id }))
        }
        (&Method::PUT, ["sessions", id, "instruction"]) => {
            let s: SetInstruction =
                serde_json::from_value(parse("instruction")?).map_err(|e| (400, format!("instruction: {e}")))?;
            let sess = sessions.get_mut(*id).ok_or((404, format!("no session {id}")))?;
            sess.instruction = s.instruction;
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
        (&Method::GET, ["sessions"]) => Ok(serde_json::json!({ "open": sessions.len() })),
        (&Method::DELETE, ["sessions", id]) => {
            sessions.remove(*id).ok_or((404, format!("no session {id}")))?;
            Ok(serde_json::json!({}))
        }
        _ => Err((404, format!("no route {method} {url}"))),
    }
}

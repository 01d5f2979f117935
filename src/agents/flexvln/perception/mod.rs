//! Step 1, perception: the room of everything that turns a viewpoint into the agent's
//! observation text (`Height off ground is {h} meters. {Current position}. {Orientation}:
//! {Scene description}. Objects in 3m: {objects}.`).
//!
//! # Layout
//! - here: [`Perception`], the run's perception: the source the experiment names, the
//!   current position, and the memos that make each (viewpoint, heading) cost its LLM calls
//!   once per run.
//! - [`annotations`]: the `annotations` source (REVERIE's ground-truth objects: an oracle
//!   detector) and the [`Observation`] text.
//! - [`precomputed`]: the `precomputed` source (observations made offline).
//! - [`scenes`]: scene descriptions from the house regions (ground truth), for the
//!   `annotations` views and the moves' `facing toward {scene}`.
//! - [`vlm`]: the `vlm` source, the paper's two-round MLLM conversation over four views
//!   rendered from MP3D skyboxes ([`skybox`]).
//! - [`position`]: the current-position role, its schema and parser.
//! - [`config`]: the `[perception]` section.
//! - its actor: `actors/flexvln/perception.rs` ([`PerceptionActor`], the design card's
//!   supervised perception model), which serves the `annotations` and `precomputed`
//!   observations; the LLM calls (position, `vlm`) go through [`crate::agents::flexvln::ask`].

pub mod annotations;
pub mod config;
pub mod position;
pub mod precomputed;
pub mod scenes;
pub mod skybox;
pub mod vlm;

pub use crate::actors::flexvln::perception::{Perceive, PerceptionActor};
pub use annotations::{Observation, View};
pub use config::{PerceptionConfig, PerceptionSource, PositionMode};
pub use scenes::{SceneSource, Scenes};

use actix::Addr;
use dashmap::DashMap;
use std::collections::HashMap;
use std::sync::Arc;

use crate::actors::supervision::ask_actor;
use crate::agents::flexvln::ask::{Asker, Stop};
use crate::benchmark::objects::ObjectIndex;
use crate::env::geometry::Sector;
use crate::env::{NavGraph, NodeIx};
use precomputed::{bucket, PrecomputedObservations};
use vlm::VlmView;

/// The perception of one run.
pub struct Perception {
    config: PerceptionConfig,
    objects: Arc<ObjectIndex>,
    actor: Addr<PerceptionActor>,
    /// Current position per (scan, viewpoint), inferred once per run. Guards of these maps
    /// are never held across an `.await`: each is read or written in one statement.
    positions: DashMap<(String, String), String>,
    /// `vlm` perceptions per (scan, viewpoint, heading bucket).
    vlm: DashMap<(String, String, u16), Arc<VlmView>>,
    /// The house regions' scenes (`perception.scenes = "regions"`).
    scenes: Option<Arc<Scenes>>,
}

impl Perception {
    /// Start the perception actor (in the current actix system).
    pub fn start(
        config: PerceptionConfig,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        precomputed: Option<Arc<PrecomputedObservations>>,
        scenes: Option<Arc<Scenes>>,
    ) -> Perception {
        // Only the annotations source takes its views' scenes from the regions: the others
        // bring their own.
        let view_scenes = scenes
            .clone()
            .filter(|_| config.source == PerceptionSource::Annotations);
        Perception {
            actor: PerceptionActor::start_supervised(graphs, objects.clone(), precomputed, view_scenes),
            config,
            objects,
            positions: DashMap::new(),
            vlm: DashMap::new(),
            scenes,
        }
    }

    pub fn actor(&self) -> &Addr<PerceptionActor> {
        &self.actor
    }

    /// Step 1: the observation of `ix` for an agent facing `heading`.
    pub async fn observe(&self, ask: &Asker, graph: &NavGraph, ix: NodeIx, heading: f64) -> Result<Observation, Stop> {
        if self.config.source == PerceptionSource::Vlm {
            return Ok(self.vlm_view(ask, graph, ix, heading).await?.observation.clone());
        }
        let scan = graph.scan().to_string();
        let mut obs = ask_actor(&self.actor, || Perceive {
            scan: scan.clone(),
            viewpoint: ix,
            heading,
        })
        .await?;
        if self.config.position == PositionMode::Llm && self.config.source == PerceptionSource::Annotations {
            let key = (scan, graph.id(ix).to_string());
            let known = self.positions.get(&key).map(|p| p.clone());
            let position = match known {
                Some(p) => p,
                None => {
                    // Orientation-independent input so one answer serves every heading.
                    let objects = self.objects.objects_at(graph.scan(), graph.id(ix));
                    let north = annotations::from_annotations(graph, ix, 0.0, objects, None);
                    let p = ask.ask(&position::Position, &north).await?;
                    self.positions.insert(key, p.clone());
                    p
                }
            };
            obs.current_position = Some(position);
        }
        Ok(obs)
    }

    /// The image of the view towards `sector`, when the source rendered one (`vlm`).
    pub async fn image(
        &self,
        ask: &Asker,
        graph: &NavGraph,
        ix: NodeIx,
        heading: f64,
        sector: Sector,
    ) -> Result<Option<Arc<Vec<u8>>>, Stop> {
        if self.config.source != PerceptionSource::Vlm {
            return Ok(None);
        }
        Ok(Some(
            self.vlm_view(ask, graph, ix, heading).await?.images[sector as usize].clone(),
        ))
    }

    /// The scene of `ix` seen facing `heading` (its Front view's scene phrase), for the
    /// moves' `facing toward {scene}`: from the house regions, so a function of the scan,
    /// viewpoint and heading only; `None` with `perception.scenes = "none"`.
    pub fn scene_toward(&self, graph: &NavGraph, ix: NodeIx, heading: f64) -> Option<String> {
        self.scenes.as_ref().map(|s| s.view(graph, ix, heading, Sector::Front))
    }

    /// The `vlm` perception of `ix` at `heading`'s bucket, memoised.
    async fn vlm_view(&self, ask: &Asker, graph: &NavGraph, ix: NodeIx, heading: f64) -> Result<Arc<VlmView>, Stop> {
        let key = (graph.scan().to_string(), graph.id(ix).to_string(), bucket(heading));
        if let Some(v) = self.vlm.get(&key).map(|v| v.clone()) {
            return Ok(v);
        }
        let root = self.config.images.clone().unwrap_or_default();
        let view = vlm::perceive(ask, &root, self.config.image_size, &self.objects, graph, ix, heading).await?;
        let view = Arc::new(view);
        self.vlm.insert(key, view.clone());
        Ok(view)
    }
}

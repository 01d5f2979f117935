//! [`PerceptionActor`]: the perception model of Step 1, supervised (the design card's
//! "perception model" actor). It turns (scan, viewpoint, heading) into the observation of the
//! `annotations` or `precomputed` source; the room around it is
//! [`crate::agents::flexvln::perception`], which adds the position inference and the `vlm`
//! source (LLM calls through the gateway) and memoises them.

use actix::prelude::*;
use std::collections::HashMap;
use std::sync::Arc;

use crate::actors::supervision::{guarded, supervised_basics, ModelError};
use crate::agents::flexvln::perception::annotations::{self, Observation};
use crate::agents::flexvln::perception::precomputed::PrecomputedObservations;
use crate::agents::flexvln::perception::scenes::Scenes;
use crate::benchmark::objects::ObjectIndex;
use crate::env::{NavGraph, NodeIx};

pub struct PerceptionActor {
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    objects: Arc<ObjectIndex>,
    precomputed: Option<Arc<PrecomputedObservations>>,
    /// The views' scenes of the `annotations` source, when the experiment has them.
    scenes: Option<Arc<Scenes>>,
    restarts: u32,
}

impl PerceptionActor {
    pub fn start_supervised(
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        precomputed: Option<Arc<PrecomputedObservations>>,
        scenes: Option<Arc<Scenes>>,
    ) -> Addr<PerceptionActor> {
        Supervisor::start(move |_| PerceptionActor {
            graphs,
            objects,
            precomputed,
            scenes,
            restarts: 0,
        })
    }
}

impl Actor for PerceptionActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for PerceptionActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
    }
}

/// Step 1 for one (scan, viewpoint, heading).
#[derive(Message)]
#[rtype(result = "Result<Observation, ModelError>")]
pub struct Perceive {
    pub scan: String,
    pub viewpoint: NodeIx,
    pub heading: f64,
}

impl Handler<Perceive> for PerceptionActor {
    type Result = Result<Observation, ModelError>;
    fn handle(&mut self, m: Perceive, ctx: &mut Self::Context) -> Self::Result {
        let (graphs, objects, pre) = (self.graphs.clone(), self.objects.clone(), self.precomputed.clone());
        let scenes = self.scenes.clone();
        guarded("perception", ctx, move || {
            let g = graphs
                .get(&m.scan)
                .ok_or_else(|| ModelError::Failed(format!("no graph for scan {}", m.scan)))?;
            match &pre {
                Some(p) => p.get(g, m.viewpoint, m.heading).map_err(ModelError::Failed),
                None => {
                    let mut obs = annotations::from_annotations(
                        g,
                        m.viewpoint,
                        m.heading,
                        objects.objects_at(&m.scan, g.id(m.viewpoint)),
                        None,
                    );
                    if let Some(s) = &scenes {
                        for v in &mut obs.views {
                            v.scene = Some(s.view(g, m.viewpoint, m.heading, v.sector));
                        }
                    }
                    Ok(obs)
                }
            }
        })
    }
}

supervised_basics!(PerceptionActor, "perception");

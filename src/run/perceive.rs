//! `flexvln perceive`: run the `vlm` perception source offline over every viewpoint (and the
//! four heading buckets) of a split's scans, and write the observations in the format the
//! `precomputed` source reads (see [`crate::agents::flexvln::perception::precomputed`]).

use futures::StreamExt;
use serde_json::json;
use std::path::PathBuf;
use std::sync::Arc;

use super::config::ExperimentConfig;
use super::dir::write_atomic;
use super::runtime::{Runtime, RuntimePlan};
use super::EvalError;
use crate::agents::flexvln::ask::Asker;
use crate::agents::flexvln::perception::{vlm, PerceptionSource};
use crate::benchmark::objects::ObjectIndex;
use crate::datadir::DataRoot;
use crate::env::{GraphStore, NodeIx};
use crate::llm::cache::ResponseCache;
use crate::llm::Ledger;
use crate::prompts::PromptSet;

#[derive(Debug, Clone, Default)]
pub struct PerceiveOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    /// Scans to cover (default: those of the config's split).
    pub scans: Option<Vec<String>>,
    /// At most this many viewpoints (all four buckets each).
    pub limit: Option<usize>,
    pub concurrency: usize,
}

/// Returns the number of records written.
pub fn perceive(root: &DataRoot, opts: &PerceiveOptions) -> Result<usize, EvalError> {
    let config = ExperimentConfig::load(&opts.config)?;
    if config.perception.source != PerceptionSource::Vlm {
        return Err(EvalError::Selection(format!(
            "{}: perception.source must be \"vlm\" for flexvln perceive",
            opts.config.display()
        )));
    }
    config.check_roles(&opts.config)?;
    let prompts = PromptSet::load(&PromptSet::default_dir())?;
    let store = GraphStore::open(&root.connectivity_dir())?;
    let scans: Vec<String> = match &opts.scans {
        Some(s) => s.clone(),
        None => {
            let eps = crate::benchmark::datasets::load(root, config.run.dataset.kind(), &config.run.split, None)?;
            let mut s: Vec<String> = eps.into_iter().map(|e| e.scan).collect();
            s.sort();
            s.dedup();
            s
        }
    };
    let objects = Arc::new(ObjectIndex::load(&root.reverie_bboxes())?);
    let mut jobs: Vec<(Arc<crate::env::NavGraph>, NodeIx)> = Vec::new();
    for scan in &scans {
        let g = store.get(scan)?;
        for ix in 0..g.len() as NodeIx {
            jobs.push((g.clone(), ix));
        }
    }
    if let Some(n) = opts.limit {
        jobs.truncate(n);
    }
    let ledger_path = opts.out.with_extension("ledger.jsonl");
    let ledger = Arc::new(Ledger::open("perceive", Some(&ledger_path))?);
    let cache = Arc::new(ResponseCache::new(config.llm.cache.mode, config.llm.cache.dir.clone()));
    let images_root = config.perception.images.clone().unwrap_or_default();
    // A spawned engine (e.g. a vision model under llama-server) logs next to the output.
    let log_dir = opts
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."))
        .to_path_buf();
    let runtime = Runtime::start(RuntimePlan {
        llm: config.llm.clone(),
        cache,
        spend: ledger.clone(),
        max_usd: None,
        limit_share: None,
        log_dir,
    })?;
    let (llm, prompts) = (Arc::new(config.llm.clone()), Arc::new(prompts));
    let lines: Vec<Result<String, String>> = runtime.block_on(|gateways| async move {
        let gateway = match gateways.front(None).await {
            Ok(g) => g,
            Err(e) => return vec![Err(e.to_string())],
        };
        // No episode: the calls carry no tag in the ledger.
        let ask = Asker::new(llm, prompts, gateway, None);
        let work = jobs.iter().flat_map(|(g, ix)| [0u16, 90, 180, 270].map(|b| (g.clone(), *ix, b)));
        futures::stream::iter(work)
            .map(|(g, ix, b)| {
                let (ask, objects, images_root) = (&ask, &objects, &images_root);
                async move {
                    let view = vlm::perceive(ask, images_root, config.perception.image_size, objects, &g, ix, f64::from(b).to_radians())
                        .await
                        .map_err(|e| format!("{} {}: {e}", g.scan(), g.id(ix)))?;
                    let o = &view.observation;
                    Ok(json!({
                        "scan": g.scan(), "viewpoint": g.id(ix), "heading_deg": b,
                        "current_position": o.current_position,
                        "views": o.views.iter().map(|v| json!({"sector": v.sector.name(), "scene": v.scene, "objects": v.objects})).collect::<Vec<_>>(),
                    })
                    .to_string())
                }
            })
            .buffer_unordered(opts.concurrency.max(1))
            .collect()
            .await
    });
    runtime.stop();
    ledger.flush()?;
    let mut text = String::new();
    let mut written = 0;
    for l in lines {
        match l {
            Ok(line) => {
                text.push_str(&line);
                text.push('\n');
                written += 1;
            }
            Err(e) => tracing::error!("perception failed: {e}"),
        }
    }
    write_atomic(&opts.out, text.as_bytes())?;
    Ok(written)
}

//! `flexvln follower dataset|validate`: the Rust half of training (the Python half is
//! `scripts/train_followers.py`), and a quick sequential check of a model on a split.

use clap::{Args, Subcommand};
use rand::SeedableRng;
use std::path::PathBuf;
use std::sync::Arc;

use flexvln::agents::flexvln::followers::dataset::{self, DatasetOptions, Driver};
use flexvln::agents::flexvln::followers::features::{FeatureSpec, ModelKind, Vocab};
use flexvln::agents::flexvln::followers::model::{self as follower_model, FollowerModel};
use flexvln::agents::flexvln::followers::world::{FollowerWorld, RegionIndex};
use flexvln::benchmark::objects::ObjectIndex;
use flexvln::benchmark::score::{score_entries, ScoreOptions, ScoringContext};
use flexvln::benchmark::submission::{Entry, Step};
use flexvln::benchmark::DatasetKind;
use flexvln::datadir::DataRoot;

#[derive(Debug, thiserror::Error)]
pub enum FollowerCliError {
    #[error(transparent)]
    Score(#[from] flexvln::benchmark::score::ScoreError),
    #[error(transparent)]
    Dataset(#[from] flexvln::benchmark::DatasetError),
    #[error(transparent)]
    Model(#[from] follower_model::FollowerModelError),
    #[error("{0}")]
    Other(String),
}

#[derive(Subcommand)]
pub enum FollowerCommand {
    /// Roll out the teacher on a split and write training rows for one model kind
    Dataset(DatasetArgs),
    /// Run one model alone on a split (sequential, no LLM) and print the official metrics
    Validate(ValidateArgs),
    /// Serve a model behind the HTTP follower protocol (a reference server and template)
    Serve(ServeArgs),
}

#[derive(Args)]
pub struct ServeArgs {
    /// A model directory, or `builtin:<name>` for a shipped model
    #[arg(long)]
    model: String,
    /// Loopback port (0: any free port; the address is printed on the first line)
    #[arg(long, default_value_t = 0)]
    port: u16,
}

#[derive(Args)]
pub struct DatasetArgs {
    /// xmodal | history | topo
    #[arg(long)]
    kind: String,
    /// r2r (default) or reverie (its instructions_l, the fine-grained instructions)
    #[arg(long, default_value = "r2r")]
    dataset: String,
    #[arg(long, default_value = "train")]
    split: String,
    /// Vocabulary file to use (default: build one of --vocab-size words from the split)
    #[arg(long, value_name = "FILE")]
    vocab: Option<PathBuf>,
    #[arg(long, default_value_t = 100)]
    vocab_size: usize,
    /// One roll-out per instruction per value (probability of a random move)
    #[arg(long, value_delimiter = ',', default_value = "0,0.3")]
    noise: Vec<f64>,
    /// DAgger: roll out with this model directory instead of the teacher
    #[arg(long, value_name = "DIR")]
    policy: Option<PathBuf>,
    #[arg(long, default_value_t = 15)]
    max_moves: usize,
    /// The share of instructions rolled out as 2-3 concatenated sub-guidances instead of whole
    #[arg(long, default_value_t = 0.0)]
    split_share: f64,
    /// The move budget of each sub-guidance (the pipeline's follower.max_moves)
    #[arg(long, default_value_t = 5)]
    guidance_moves: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// At most this many episodes
    #[arg(long)]
    limit: Option<usize>,
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Args)]
pub struct ValidateArgs {
    /// The model directory
    #[arg(long, value_name = "DIR")]
    model: PathBuf,
    #[arg(long, default_value = "r2r")]
    dataset: String,
    #[arg(long, default_value = "val_seen")]
    split: String,
    #[arg(long, default_value_t = 15)]
    max_moves: usize,
    /// Give each instruction as 2 or 3 concatenated sub-guidances (alternately), one after the
    /// other with the map kept, as the pipeline does; also reports the share of sub-guidances
    /// that ended at their sub-goal
    #[arg(long)]
    segmented: bool,
    /// The move budget of each sub-guidance (with --segmented)
    #[arg(long, default_value_t = 5)]
    guidance_moves: usize,
    #[arg(long)]
    limit: Option<usize>,
}

/// Episodes with R2R-style instructions: R2R as is; REVERIE one per `instructions_l` entry.
fn fine_grained(ctx: &ScoringContext) -> Vec<flexvln::benchmark::Episode> {
    match ctx.dataset {
        DatasetKind::Reverie => ctx
            .episodes
            .iter()
            .flat_map(|e| {
                e.fine_instructions.first().map(|i| flexvln::benchmark::Episode {
                    instruction: i.clone(),
                    ..e.clone()
                })
            })
            .collect(),
        _ => ctx.episodes.clone(),
    }
}

fn load(root: &DataRoot, dataset: &str, split: &str) -> Result<(ScoringContext, Arc<FollowerWorld>), FollowerCliError> {
    let kind = match dataset {
        "r2r" => DatasetKind::R2r,
        "reverie" => DatasetKind::Reverie,
        other => {
            return Err(FollowerCliError::Other(format!(
                "--dataset {other}: expected r2r or reverie"
            )))
        }
    };
    let ctx = ScoringContext::load(root, kind, split)?;
    let objects = match &ctx.objects {
        Some(o) => o.clone(),
        None => Arc::new(ObjectIndex::load(&root.reverie_bboxes())?),
    };
    let regions = RegionIndex::load(root)?;
    let world = Arc::new(FollowerWorld::build(&ctx.graphs, &objects, &regions));
    Ok((ctx, world))
}

pub fn run(cmd: FollowerCommand, root: &DataRoot) -> Result<(), FollowerCliError> {
    match cmd {
        FollowerCommand::Dataset(a) => {
            let kind = ModelKind::parse(&a.kind).ok_or_else(|| {
                FollowerCliError::Other(format!("--kind {}: expected xmodal, history or topo", a.kind))
            })?;
            let (ctx, world) = load(root, &a.dataset, &a.split)?;
            let mut episodes = fine_grained(&ctx);
            if let Some(n) = a.limit {
                episodes.truncate(n);
            }
            let vocab = match &a.vocab {
                Some(p) => Vocab::load(p).map_err(FollowerCliError::Other)?,
                None => Vocab::build(episodes.iter().map(|e| e.instruction.as_str()), a.vocab_size),
            };
            let spec = FeatureSpec { kind, vocab };
            let mut policy = match &a.policy {
                Some(p) => Some(FollowerModel::load(p)?),
                None => None,
            };
            let opts = DatasetOptions {
                noise: a.noise.clone(),
                seed: a.seed,
                max_moves: a.max_moves,
                split_share: a.split_share,
                guidance_moves: a.guidance_moves,
                policy: policy.as_mut(),
            };
            let summary =
                dataset::write(&ctx.graphs, &world, &spec, &episodes, &a.out, opts).map_err(FollowerCliError::Other)?;
            println!("{}", serde_json::to_string(&summary).unwrap_or_default());
            Ok(())
        }
        FollowerCommand::Serve(a) => {
            let dir = match a.model.strip_prefix("builtin:") {
                Some(name) => follower_model::followers_root().join(name),
                None => PathBuf::from(&a.model),
            };
            let model = FollowerModel::load(&dir)?;
            let store = flexvln::env::store::GraphStore::open(&root.connectivity_dir())
                .map_err(|e| FollowerCliError::Other(e.to_string()))?;
            store
                .preload(None, flexvln::env::store::default_threads())
                .map_err(|e| FollowerCliError::Other(e.to_string()))?;
            let mut graphs = std::collections::HashMap::new();
            for scan in store.scans().map(str::to_string).collect::<Vec<_>>() {
                let g = store.get(&scan).map_err(|e| FollowerCliError::Other(e.to_string()))?;
                graphs.insert(scan, g);
            }
            let objects = ObjectIndex::load(&root.reverie_bboxes())?;
            let regions = RegionIndex::load(root)?;
            let world = Arc::new(FollowerWorld::build(&graphs, &objects, &regions));
            let listener = std::net::TcpListener::bind(("127.0.0.1", a.port))
                .map_err(|e| FollowerCliError::Other(format!("binding 127.0.0.1:{}: {e}", a.port)))?;
            let addr = listener.local_addr().map(|a| a.to_string()).unwrap_or_default();
            println!("listening on http://{addr}");
            use std::io::Write;
            let _ = std::io::stdout().flush();
            flexvln::agents::flexvln::followers::http::serve(listener, model, world, Arc::new(graphs))
                .map_err(|e| FollowerCliError::Other(format!("follower server on {addr}: {e}")))?;
            Ok(())
        }
        FollowerCommand::Validate(a) => {
            let (ctx, world) = load(root, &a.dataset, &a.split)?;
            let mut model = FollowerModel::load(&a.model)?;
            let spec = model.spec.clone();
            let mut episodes = fine_grained(&ctx);
            if let Some(n) = a.limit {
                episodes.truncate(n);
            }
            let started = std::time::Instant::now();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let mut entries = Vec::with_capacity(episodes.len());
            let mut steps = 0usize;
            let (mut subgoals, mut reached) = (0usize, 0usize);
            for (i, ep) in episodes.iter().enumerate() {
                let g = &ctx.graphs[&ep.scan];
                let mut driver = Driver::Model {
                    model: &mut model,
                    noise: 0.0,
                };
                let split = if a.segmented {
                    dataset::segments(&ep.instruction, ep.gt_path.len(), 2 + i % 2)
                } else {
                    None
                };
                let guidances = dataset::guidances(g, ep, split.as_deref(), a.max_moves, a.guidance_moves);
                let r = dataset::rollout(g, &world, &spec, ep, &guidances, &mut driver, false, &mut rng)
                    .map_err(FollowerCliError::Other)?;
                if split.is_some() {
                    // The sub-goals before the last (the last is the episode's goal, in SR).
                    subgoals += r.reached.len() - 1;
                    reached += r.reached[..r.reached.len() - 1].iter().filter(|&&x| x).count();
                }
                steps += r.path.len();
                let traj = r
                    .path
                    .iter()
                    .map(|&n| Step {
                        viewpoint: g.id(n).to_string(),
                        heading: 0.0,
                        elevation: 0.0,
                    })
                    .collect();
                entries.push(Entry::new(ep.instr_id.clone(), traj));
            }
            let elapsed = started.elapsed();
            // REVERIE fine-grained: score navigation only, on the episodes that had one.
            let scored = ScoringContext {
                episodes: episodes.clone(),
                ..ctx
            };
            let report = score_entries(
                &scored,
                &entries,
                ScoreOptions {
                    expand: false,
                    allow_missing: false,
                },
                "validate",
            )?;
            let mut j = report.to_json();
            j["model"] = model.meta.name.clone().into();
            j["us_per_step"] = (elapsed.as_secs_f64() * 1e6 / steps.max(1) as f64).into();
            if a.segmented {
                j["segmented"] = true.into();
                j["subgoals"] = subgoals.into();
                j["subgoal_sr"] = (100.0 * reached as f64 / subgoals.max(1) as f64).into();
            }
            println!("{}", serde_json::to_string(&j).unwrap_or_default());
            Ok(())
        }
    }
}

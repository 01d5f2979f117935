//! The `flexvln` command line. Library code lives in `flexvln::*`; this file only parses
//! arguments, sets up logging and prints results.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

mod cli;

use flexvln::agents::baseline::{self, BaselineAgent};
use flexvln::benchmark::score::{score_file, ScoreOptions, ScoreReport, ScoringContext};
use flexvln::benchmark::stats::{self, CiMethod, CiOptions, IntervalSet};
use flexvln::benchmark::{datasets, metrics, submission, DatasetKind};
use flexvln::datadir::DataRoot;

#[derive(Parser)]
#[command(
    name = "flexvln",
    version = concat!(env!("CARGO_PKG_VERSION"), " (", env!("FLEXVLN_GIT_REVISION"), ")"),
    about = "Run and evaluate the FlexVLN agent for Vision-and-Language Navigation"
)]
struct Cli {
    /// Data root (default: $FLEXVLN_DATA, else ../shared/data if present, else the user cache dir)
    #[arg(long, global = true, value_name = "DIR")]
    data_dir: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Download (`fetch`) or verify (`check`) the benchmark annotations
    Data {
        #[command(subcommand)]
        cmd: cli::data::DataCommand,
    },
    /// Score a submission file in the official format against a split
    Score(ScoreArgs),
    /// Write a baseline submission (shortest-path oracle or seeded random walk)
    Baseline(BaselineArgs),
    /// Print a split's episodes as JSON lines (what the loaders built, e.g. CVDN-target)
    Episodes(EpisodesArgs),
    /// Run a split with the experiment's agent (FlexVLN, or NavGPT with `agent = "navgpt"`) into a run directory
    Eval(EvalArgs),
    /// Run a grid of experiments as one session (one gateway, cache and rate limit), each in
    /// its own run directory; resumable as a whole
    Sweep(SweepArgs),
    /// Run the vlm perception source offline and write a precomputed observations file
    Perceive(PerceiveArgs),
    /// Join the shards of one run into a run directory (metrics recomputed from the records)
    Merge {
        /// The shards' run directories
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The merged run directory
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Print the metrics as one JSON object
        #[arg(long)]
        json: bool,
    },
    /// Trained followers: training rows (`dataset`), a model alone (`validate`), the HTTP protocol (`serve`)
    Follower {
        #[command(subcommand)]
        cmd: cli::follower::FollowerCommand,
    },
    /// Write one self-contained HTML page (and Markdown) of run directories: metric tables,
    /// cost, latency, failure reasons, trajectory plots
    Report(ReportArgs),
    /// Compare two run directories over their common episodes: B − A per metric with its
    /// bootstrap interval, exact McNemar (SR, OSR, RGS) and sign-flip (the others) tests
    Compare(CompareArgs),
    /// The LLM gateway: benchmark a provider, summarise a ledger, run a loopback mock server
    Llm {
        #[command(subcommand)]
        cmd: LlmCommand,
    },
}

#[derive(Args)]
struct ReportArgs {
    /// Run directories written by `eval` or `merge` (one still in progress is reported as partial)
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// The HTML page; the Markdown is written next to it, with the extension .md
    #[arg(long, value_name = "FILE", default_value = "report.html")]
    out: PathBuf,
    /// Trajectory plots per run: the first N episodes in split order, plus up to N failed ones
    #[arg(long, value_name = "N", default_value_t = 10)]
    plots: usize,
    /// Plot exactly these episodes (comma-separated ids) instead
    #[arg(long, value_delimiter = ',', value_name = "ID,...")]
    plot_episodes: Option<Vec<String>>,
    #[command(flatten)]
    ci: CiArgs,
}

/// How the confidence intervals are made (docs/statistics.md).
#[derive(Args)]
struct CiArgs {
    /// Bootstrap of the 95 % intervals: auto (whole scans where episodes share scans, else
    /// episodes), episodes, or scans
    #[arg(long = "ci", value_name = "METHOD", default_value = "auto", value_parser = ci_method())]
    ci_method: CiMethod,
    /// Bootstrap resamples (and random sign patterns of the sign-flip tests)
    #[arg(long, value_name = "N", default_value_t = stats::DEFAULT_RESAMPLES)]
    resamples: usize,
    /// Seed of the resamples
    #[arg(long, value_name = "N", default_value_t = 0)]
    ci_seed: u64,
}

impl CiArgs {
    fn options(&self) -> Result<CiOptions> {
        let o = CiOptions {
            method: self.ci_method,
            resamples: self.resamples,
            seed: self.ci_seed,
            ..Default::default()
        };
        o.validate().map_err(|e| anyhow::anyhow!("--{e}"))?;
        Ok(o)
    }
}

#[derive(Args)]
struct CompareArgs {
    /// Run A (the base): a run directory written by `eval`, `merge` or `sweep`
    a: PathBuf,
    /// Run B: the differences are B − A
    b: PathBuf,
    /// Print one JSON object
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    ci: CiArgs,
}

#[derive(Args)]
struct PerceiveArgs {
    /// An experiment file with perception.source = "vlm"
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// Output JSON-lines file (the precomputed source's format)
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Only these scans (comma-separated; default: the config's split's scans)
    #[arg(long, value_delimiter = ',')]
    scans: Option<Vec<String>>,
    /// At most this many viewpoints (four heading buckets each)
    #[arg(long)]
    limit: Option<usize>,
    /// Perceptions in flight
    #[arg(long, default_value_t = 16)]
    concurrency: usize,
}

#[derive(Args)]
struct EvalArgs {
    /// The experiment file (configs/*.toml)
    #[arg(long, value_name = "FILE", required_unless_present = "resume")]
    config: Option<PathBuf>,
    /// Run shard I of N of the selected episodes, written I/N (default: from
    /// SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT, or JOB_COMPLETION_INDEX/FLEXVLN_SHARD_COUNT)
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Continue the run in this directory (finished episodes are kept; the manifest must match)
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "out", "limit", "episodes"])]
    resume: Option<PathBuf>,
    /// Run only the first N episodes of the split
    #[arg(long)]
    limit: Option<usize>,
    /// Run only these episode ids (comma-separated)
    #[arg(long, value_delimiter = ',')]
    episodes: Option<Vec<String>>,
    /// Episodes in flight (default: the config's run.concurrency)
    #[arg(long)]
    concurrency: Option<usize>,
    /// Run directory (default: runs/<config name>-<unix time>)
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Stop making paid LLM calls once this many dollars are spent
    #[arg(long, value_name = "USD")]
    max_usd: Option<f64>,
    /// Print the metrics as one JSON object
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct SweepArgs {
    /// The sweep file (see configs/sweep_ablations.toml)
    #[arg(value_name = "SWEEP.toml", required_unless_present = "resume")]
    file: Option<PathBuf>,
    /// Sweep directory (default: runs/<sweep name>)
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Continue the sweep in this directory: finished runs are skipped, partial ones resumed
    #[arg(long, value_name = "SWEEP_DIR", conflicts_with_all = ["file", "out", "limit"])]
    resume: Option<PathBuf>,
    /// List the runs (and, for an existing sweep, where each stands) after checking every
    /// file, key, value and model; run nothing, write nothing
    #[arg(long)]
    dry_run: bool,
    /// Episodes in flight across the sweep (default: the sweep file's, else the largest run.concurrency)
    #[arg(long)]
    concurrency: Option<usize>,
    /// Only the first N episodes of every run
    #[arg(long)]
    limit: Option<usize>,
    /// Stop making paid LLM calls once the sweep has spent this many dollars
    #[arg(long, value_name = "USD")]
    max_usd: Option<f64>,
    /// Run shard I of N of every run's episodes (as `eval --shard`)
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Print the summary as JSON
    #[arg(long)]
    json: bool,
    /// The run the summary compares every other run with (paired differences with intervals
    /// and tests; overrides the sweep file's `[sweep] base`)
    #[arg(long, value_name = "RUN")]
    base: Option<String>,
}

#[derive(Subcommand)]
enum LlmCommand {
    /// Send N chat requests through the gateway and report latency, throughput, 429s and cost
    Bench(BenchArgs),
    /// Summarise a ledger file (calls, tokens, cost, inference time by role and model)
    Ledger {
        /// A ledger.jsonl written by the gateway
        file: PathBuf,
        /// Print the summary as JSON
        #[arg(long)]
        json: bool,
    },
    /// Serve a loopback OpenAI-compatible mock endpoint (for dry runs of configs)
    MockServer(MockArgs),
}

#[derive(Args)]
struct BenchArgs {
    /// Experiment file whose [llm] section defines the model (else: flags, OpenAI defaults)
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// With --config: the model key to call (default: the only / first one). Without: the
    /// provider model name
    #[arg(long)]
    model: Option<String>,
    /// Endpoint base URL (default: the config's, else $OPENAI_BASE_URL, else OpenAI)
    #[arg(long)]
    base_url: Option<String>,
    /// Name of the environment variable holding the API key (default: OPENAI_API_KEY for OpenAI)
    #[arg(long)]
    api_key_env: Option<String>,
    /// Requests-per-minute limit (overrides the config)
    #[arg(long)]
    rpm: Option<u32>,
    /// Tokens-per-minute limit (overrides the config)
    #[arg(long)]
    tpm: Option<u64>,
    /// Most calls in flight at the provider (overrides the config)
    #[arg(long)]
    max_in_flight: Option<usize>,
    /// Number of requests
    #[arg(long)]
    requests: usize,
    /// Requests issued concurrently
    #[arg(long)]
    concurrency: usize,
    /// Approximate prompt length in tokens
    #[arg(long, default_value_t = 100)]
    prompt_tokens: usize,
    /// max_tokens of each request
    #[arg(long)]
    max_tokens: Option<u32>,
    /// Write the ledger of the bench calls here
    #[arg(long, value_name = "FILE")]
    ledger: Option<PathBuf>,
    /// Stop making calls once this many dollars are spent (calls in flight finish)
    #[arg(long, value_name = "USD")]
    max_usd: Option<f64>,
    /// Print one JSON object
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct MockArgs {
    /// Port on 127.0.0.1 (0 = any free port; the URL is printed)
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// Latency added to every reply, in milliseconds
    #[arg(long, default_value_t = 0)]
    latency_ms: u64,
    /// Requests-per-minute the mock enforces with 429 + Retry-After
    #[arg(long)]
    rpm: Option<u32>,
    /// Tokens-per-minute the mock enforces
    #[arg(long)]
    tpm: Option<u64>,
    /// Reply with this content instead of echoing the last user message
    #[arg(long)]
    reply: Option<String>,
    /// Answer every agent's prompts (FlexVLN's and NavGPT's) with rule-based replies in their
    /// formats, as JSON when a request carries a reply schema (dry runs and benchmarks of
    /// `flexvln eval` without a model)
    #[arg(long, conflicts_with = "reply")]
    flexvln: bool,
    /// Answer this fraction (0 to 1) of requests, drawn at random, with 429 rate_limit_exceeded
    #[arg(long, default_value_t = 0.0, value_name = "FRACTION")]
    rate_limit_fraction: f64,
    /// The Retry-After of those 429s, verbatim (e.g. 0.5, 2, 250ms); default: no Retry-After
    #[arg(long, value_name = "VALUE", requires = "rate_limit_fraction")]
    rate_limit_retry_after: Option<String>,
    /// Seed of the random draws (latency, 429s)
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct SplitArgs {
    /// Dataset: reverie, r2r, cvdn (CVDN-target, reconstructed from NDH) or soon
    #[arg(long)]
    dataset: DatasetKind,
    /// Split name, e.g. val_unseen; for REVERIE data_v2 files use data_v2/val_unseen
    #[arg(long)]
    split: String,
}

#[derive(Args)]
struct ScoreArgs {
    #[command(flatten)]
    split: SplitArgs,
    /// Print one JSON object (`episodes` and the lower-case metric keys) instead of a table
    #[arg(long)]
    json: bool,
    /// Fill shortest paths between consecutive viewpoints that are not graph neighbours
    #[arg(long)]
    expand: bool,
    /// Score the entries present and report coverage instead of failing on missing ids
    #[arg(long)]
    allow_missing: bool,
    /// Also write per-episode metric rows (JSON lines) to this file
    #[arg(long, value_name = "FILE")]
    per_episode: Option<PathBuf>,
    #[command(flatten)]
    ci: CiArgs,
    /// The submission file
    file: PathBuf,
}

#[derive(Args)]
struct BaselineArgs {
    /// Which baseline agent
    #[arg(long, value_parser = baseline_agent())]
    agent: BaselineAgent,
    #[command(flatten)]
    split: SplitArgs,
    /// Output submission file (`-` for stdout)
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Seed of the random walk
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args)]
struct EpisodesArgs {
    #[command(flatten)]
    split: SplitArgs,
    /// Output file (default: stdout)
    #[arg(long, value_name = "FILE")]
    out: Option<PathBuf>,
}

/// Log output goes through this: a key that slipped into a log message (a URL, a provider's
/// error text) is masked before it reaches stderr. (Control characters in untrusted values
/// are escaped where they are logged, with [`flexvln::redact::escape_control`].)
struct MaskedStderr;

impl std::io::Write for MaskedStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // The formatter writes one whole event per call.
        let text = String::from_utf8_lossy(buf);
        std::io::stderr()
            .lock()
            .write_all(flexvln::redact::mask_secrets(&text).as_bytes())?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn,flexvln=info".into()),
        )
        .with_writer(|| MaskedStderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            // Errors quote files, ids and providers: no key, no raw control character.
            eprintln!("error: {}", flexvln::redact::for_terminal(&format!("{e:#}")));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    let root = DataRoot::resolve(cli.data_dir.as_deref());
    tracing::debug!(root = %root.path().display(), source = %root.source(), "data root");
    match cli.command {
        Command::Data { cmd } => Ok(cli::data::run(cmd, &root)?),
        Command::Follower { cmd } => {
            cli::follower::run(cmd, &root)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Score(args) => score(&root, args),
        Command::Baseline(args) => run_baseline(&root, args),
        Command::Episodes(args) => episodes(&root, args),
        Command::Eval(args) => run_eval(&root, args),
        Command::Sweep(args) => run_sweep(&root, args),
        Command::Merge { runs, out, json } => {
            let m = flexvln::run::merge::merge(&root, &runs, &out)?;
            if !m.missing.is_empty() {
                let shown: Vec<&str> = m.missing.iter().take(5).map(String::as_str).collect();
                let more = if m.missing.len() > shown.len() { ", …" } else { "" };
                eprintln!(
                    "warning: {} of the {} selected episodes are in no run ({}{more}; all listed in {}): the metrics cover the {} that are",
                    m.missing.len(),
                    m.selected,
                    flexvln::redact::escape_control(&shown.join(", ")),
                    out.join("manifest.json").display(),
                    m.episodes
                );
            }
            if json {
                println!("{}", m.metrics);
            } else {
                println!("{} episodes merged into {}", m.episodes, out.display());
                print_metrics(&m.metrics);
                print!("{}", m.ledger.table());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Perceive(args) => {
            let opts = flexvln::run::perceive::PerceiveOptions {
                config: args.config,
                out: args.out.clone(),
                scans: args.scans,
                limit: args.limit,
                concurrency: args.concurrency,
            };
            let n = flexvln::run::perceive::perceive(&root, &opts)?;
            println!("{n} observations written to {}", args.out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Report(args) => report(&root, args),
        Command::Compare(args) => {
            let c = flexvln::report::compare::compare_dirs(&root, &args.a, &args.b, &args.ci.options()?)?;
            if args.json {
                println!("{}", serde_json::to_string(&c.to_json())?);
            } else {
                print!("{}", c.text());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Llm { cmd } => match cmd {
            LlmCommand::Bench(args) => llm_bench(args),
            LlmCommand::Ledger { file, json } => llm_ledger(&file, json),
            LlmCommand::MockServer(args) => llm_mock(args),
        },
    }
}

fn report(root: &DataRoot, args: ReportArgs) -> Result<ExitCode> {
    let t = std::time::Instant::now();
    let opts = flexvln::report::ReportOptions {
        runs: args.runs,
        plots: args.plots,
        plot_episodes: args.plot_episodes,
        ci: args.ci.options()?,
    };
    let r = flexvln::report::build(root, &opts)?;
    let md = args.out.with_extension("md");
    anyhow::ensure!(
        md != args.out,
        "--out {}: give the page a name that does not end in .md",
        args.out.display()
    );
    write_output(&args.out, r.html.as_bytes())?;
    write_output(&md, r.markdown.as_bytes())?;
    let episodes: usize = r.runs.iter().map(|x| x.files.records.len()).sum();
    println!(
        "{} run(s), {episodes} episodes, {} plots -> {} and {} ({:.2} s)",
        r.runs.len(),
        r.plots,
        args.out.display(),
        md.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

fn load_context(root: &DataRoot, split: &SplitArgs) -> Result<ScoringContext> {
    let t = std::time::Instant::now();
    let ctx = ScoringContext::load(root, split.dataset, &split.split).with_context(|| {
        format!(
            "loading {} {} from {}",
            split.dataset,
            split.split,
            root.path().display()
        )
    })?;
    tracing::info!(
        episodes = ctx.episodes.len(),
        scans = ctx.graphs.len(),
        elapsed_ms = t.elapsed().as_millis() as u64,
        "loaded {} {}",
        split.dataset,
        split.split
    );
    Ok(ctx)
}

fn score(root: &DataRoot, args: ScoreArgs) -> Result<ExitCode> {
    let ci = args.ci.options()?;
    let ctx = load_context(root, &args.split)?;
    let opts = ScoreOptions {
        expand: args.expand,
        allow_missing: args.allow_missing,
    };
    let report = score_file(&ctx, &args.file, opts)?;
    if let Some(path) = &args.per_episode {
        let mut out = String::new();
        for row in &report.rows {
            out.push_str(&serde_json::to_string(row)?);
            out.push('\n');
        }
        write_output(path, out.as_bytes())?;
    }
    let mut stdout = std::io::stdout().lock();
    if args.json {
        writeln!(stdout, "{}", serde_json::to_string(&report.to_json_with(&ci))?)?;
    } else {
        write!(stdout, "{}", render_table(&report, &report.intervals(&ci)))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn render_table(r: &ScoreReport, ci: &IntervalSet) -> String {
    let mut s = format!("{} {}: {} episodes", r.dataset, r.split, r.episodes);
    if r.episodes != r.total {
        s.push_str(&format!(
            " of {} ({:.1}% coverage)",
            r.total,
            100.0 * r.episodes as f64 / r.total.max(1) as f64
        ));
    }
    if r.reconstructed {
        s.push_str(" [reconstructed: CVDN-target rebuilt from NDH by flexvln]");
    }
    s.push('\n');
    let keys: Vec<&str> = r
        .dataset
        .metric_keys()
        .iter()
        .copied()
        .filter(|k| r.summary.get(k).is_some())
        .collect();
    let header: Vec<String> = keys.iter().map(|k| format!("{:>8}", k.to_uppercase())).collect();
    let values: Vec<String> = keys
        .iter()
        .map(|k| format!("{:>8.2}", r.summary.get(k).unwrap_or(f64::NAN)))
        .collect();
    s.push_str(&header.join(" "));
    s.push('\n');
    s.push_str(&values.join(" "));
    s.push('\n');
    let units: Vec<&str> = keys
        .iter()
        .map(|k| if metrics::is_percentage(k) { "%" } else { "m" })
        .collect();
    s.push_str(&format!(
        "(units: {})\n",
        keys.iter()
            .zip(&units)
            .map(|(k, u)| format!("{k} {u}"))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    if !ci.intervals.is_empty() {
        s.push_str(&format!(
            "{} % intervals ({}):\n",
            stats::fmt_level(ci.level),
            ci.describe()
        ));
        for k in &keys {
            if let Some(i) = ci.get(k) {
                s.push_str(&format!(
                    "{:>8} {:>8.2}  [{:.2}, {:.2}]\n",
                    k.to_uppercase(),
                    r.summary.get(k).unwrap_or(0.0),
                    i.lo,
                    i.hi
                ));
            }
        }
        if let Some(n) = &ci.note {
            s.push_str(&format!("note: {n}\n"));
        }
    }
    if r.expanded_steps > 0 {
        s.push_str(&format!("--expand inserted {} viewpoints\n", r.expanded_steps));
    }
    for w in &r.warnings {
        s.push_str(&format!("warning: {w}\n"));
    }
    s
}

fn run_baseline(root: &DataRoot, args: BaselineArgs) -> Result<ExitCode> {
    let ctx = load_context(root, &args.split)?;
    let entries = baseline::run(&ctx, args.agent, args.seed)?;
    let json = submission::to_json(ctx.dataset, &entries);
    write_output(&args.out, serde_json::to_string(&json)?.as_bytes())?;
    tracing::info!(entries = entries.len(), out = %args.out.display(), "wrote {:?} baseline", args.agent);
    Ok(ExitCode::SUCCESS)
}

fn episodes(root: &DataRoot, args: EpisodesArgs) -> Result<ExitCode> {
    let eps = datasets::load(root, args.split.dataset, &args.split.split, None)
        .with_context(|| format!("loading {} {}", args.split.dataset, args.split.split))?;
    let mut out = String::new();
    for e in &eps {
        out.push_str(&serde_json::to_string(e)?);
        out.push('\n');
    }
    match &args.out {
        Some(p) => write_output(p, out.as_bytes())?,
        None => std::io::stdout().lock().write_all(out.as_bytes())?,
    }
    Ok(ExitCode::SUCCESS)
}

/// Write `bytes` to `path` atomically (temp file + rename), or to stdout for `-`.
fn write_output(path: &Path, bytes: &[u8]) -> Result<()> {
    if path == Path::new("-") {
        std::io::stdout().lock().write_all(bytes)?;
        return Ok(());
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("out")
    ));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

fn llm_bench(args: BenchArgs) -> Result<ExitCode> {
    use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig};
    let (mut llm, key) = match &args.config {
        Some(path) => {
            let cfg = flexvln::run::ExperimentConfig::load(path)?;
            let key = match &args.model {
                Some(k) => k.clone(),
                None => cfg
                    .llm
                    .models
                    .keys()
                    .next()
                    .cloned()
                    .with_context(|| format!("{}: no [llm.models.*] defined", path.display()))?,
            };
            anyhow::ensure!(
                cfg.llm.models.contains_key(&key),
                "{}: no model key `{key}` in [llm.models]",
                path.display()
            );
            (cfg.llm, key)
        }
        None => {
            let mut llm = LlmConfig {
                models: Default::default(),
                roles: Default::default(),
                retry: Default::default(),
                cache: Default::default(),
                max_usd: None,
            };
            let name = args.model.clone().unwrap_or_else(|| "gpt-4o-mini".to_string());
            llm.models.insert("bench".into(), ModelConfig::new(&name, None));
            (llm, "bench".to_string())
        }
    };
    let m = llm.models.get_mut(&key).context("model key")?;
    if let Some(u) = &args.base_url {
        m.base_url = Some(u.clone());
    }
    if let Some(k) = &args.api_key_env {
        m.api_key_env = Some(k.clone());
    }
    m.rpm = args.rpm.or(m.rpm);
    m.tpm = args.tpm.or(m.tpm);
    m.max_in_flight = args.max_in_flight.unwrap_or(m.max_in_flight.max(args.concurrency));
    let (rpm_limit, tpm_limit) = (m.rpm, m.tpm);
    // Every request of a bench is distinct and must reach the provider.
    llm.cache.mode = CacheMode::Off;
    llm.validate(args.config.as_deref().unwrap_or(Path::new("(flags)")))?;
    // A shared limiter that cannot be reached is an error now, not on the first call.
    flexvln::run::check_limiters(&llm)?;
    let ledger = std::sync::Arc::new(flexvln::llm::Ledger::open("bench", args.ledger.as_deref())?);
    let cache = std::sync::Arc::new(flexvln::llm::cache::ResponseCache::new(CacheMode::Off, "."));
    // A model with spawn = true: its engine runs for the bench (log next to the ledger).
    let log_dir = args
        .ledger
        .as_deref()
        .and_then(Path::parent)
        .filter(|p| !p.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(std::env::temp_dir);
    let opts = flexvln::llm::bench::BenchOptions {
        model: key,
        requests: args.requests,
        concurrency: args.concurrency,
        prompt_tokens: args.prompt_tokens,
        max_tokens: args.max_tokens,
        rpm_limit,
        tpm_limit,
    };
    let runtime = flexvln::run::runtime::Runtime::start(flexvln::run::runtime::RuntimePlan {
        llm,
        cache,
        spend: ledger.clone(),
        max_usd: args.max_usd,
        limit_share: None,
        log_dir,
    })?;
    let bench_ledger = ledger.clone();
    let report = runtime.block_on(|gateways| async move {
        let addr = gateways.front(None).await?;
        anyhow::Ok(flexvln::llm::bench::run(&addr, &bench_ledger, &opts).await)
    });
    runtime.stop();
    let report = report?;
    ledger.flush()?;
    if args.json {
        let v = serde_json::json!({
            "ok": report.ok, "failed": report.failed, "attempts": report.attempts,
            "rate_limited": report.rate_limited, "retries": report.retries, "wall_s": report.wall_s,
            "achieved_rpm": report.achieved_rpm, "achieved_tpm": report.achieved_tpm,
            "p50_ms": report.p50_ms, "p95_ms": report.p95_ms, "p99_ms": report.p99_ms,
            "queue_p50_ms": report.queue_p50_ms, "queue_p95_ms": report.queue_p95_ms, "queue_p99_ms": report.queue_p99_ms,
            "tokens": report.tokens, "cost_usd": report.cost_usd,
            "rpm_limit": report.rpm_limit, "tpm_limit": report.tpm_limit, "errors": report.errors,
            "in_flight_limit": report.in_flight.as_ref().map(|l| l.limit),
            "in_flight": report.in_flight,
        });
        println!("{v}");
    } else {
        print!("{report}");
    }
    Ok(if report.failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn llm_ledger(file: &Path, json: bool) -> Result<ExitCode> {
    let records = flexvln::llm::Ledger::read(file)?;
    let summary = flexvln::llm::LedgerSummary::from_records(&records);
    if json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print!("{}", summary.table());
    }
    Ok(ExitCode::SUCCESS)
}

fn llm_mock(args: MockArgs) -> Result<ExitCode> {
    use flexvln::llm::mock::{Latency, MockConfig, MockServer, Responder};
    let mut cfg = MockConfig::default();
    if args.latency_ms > 0 {
        cfg.latency = Latency::Fixed(std::time::Duration::from_millis(args.latency_ms));
    }
    cfg.rpm = args.rpm;
    cfg.tpm = args.tpm;
    cfg.rate_limit_headers = args.rpm.is_some() || args.tpm.is_some();
    if let Some(r) = args.reply {
        cfg.responder = Responder::fixed(r);
    }
    if args.flexvln {
        cfg.responder = Responder::from_fn(flexvln::agents::scripted_reply);
    }
    anyhow::ensure!(
        (0.0..=1.0).contains(&args.rate_limit_fraction),
        "--rate-limit-fraction {}: expected a fraction between 0 and 1",
        args.rate_limit_fraction
    );
    cfg.rate_limit_fraction = args.rate_limit_fraction;
    cfg.rate_limit_retry_after = args.rate_limit_retry_after;
    cfg.seed = args.seed;
    let server = MockServer::spawn_on(cfg, args.port)?;
    println!("{}", server.base_url());
    std::io::stdout().flush()?;
    // Serve until killed.
    loop {
        std::thread::park();
    }
}

fn run_eval(root: &DataRoot, args: EvalArgs) -> Result<ExitCode> {
    let progress = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut opts = match (&args.resume, &args.config) {
        (Some(dir), _) => flexvln::run::EvalOptions::resuming(dir)?,
        (None, Some(config)) => {
            let out = args.out.clone().unwrap_or_else(|| {
                let name = config.file_stem().and_then(|s| s.to_str()).unwrap_or("run");
                let t = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0);
                PathBuf::from("runs").join(format!("{name}-{t}"))
            });
            flexvln::run::EvalOptions {
                config: config.clone(),
                out,
                limit: args.limit,
                episodes: args.episodes.clone(),
                ..Default::default()
            }
        }
        (None, None) => anyhow::bail!("give --config FILE or --resume RUN_DIR"),
    };
    opts.concurrency = args.concurrency;
    opts.max_usd = args.max_usd;
    opts.progress = progress;
    if args.resume.is_none() {
        opts.shard = shard_of(args.shard.as_deref())?;
    }
    let s = flexvln::run::eval(root, &opts)?;
    if args.json {
        println!("{}", s.metrics);
    } else {
        let t = &s.ledger.total;
        println!("{} episodes in {:.1} s -> {}", s.episodes, s.wall_s, s.out.display());
        print_metrics(&s.metrics);
        println!("end reasons: {:?}", s.end_reasons);
        if s.model_restarts > 0 {
            println!("model actors restarted {} time(s)", s.model_restarts);
        }
        if s.engine_restarts > 0 {
            println!("local engines restarted {} time(s) after a crash", s.engine_restarts);
        }
        println!(
            "LLM: {} calls ({} cache hits), {} tokens, ${:.4}, {:.1} s inference",
            t.calls,
            t.cache_hits,
            t.total_tokens(),
            t.cost_usd,
            t.inference_s
        );
        let n = s.episodes.max(1) as f64;
        println!(
            "per episode: {:.1} LLM calls, {:.0} tokens, {:.1} s each ({:.1} s of run time per episode with {} in flight)",
            t.calls as f64 / n,
            t.total_tokens() as f64 / n,
            s.mean_episode_s,
            s.wall_s / n,
            s.concurrency
        );
        if t.cost_usd == 0.0 && t.calls > t.cache_hits {
            println!(
                "cost: $0 (no prices are configured for these models: a local engine costs only its machine time)"
            );
        }
        print!("{}", s.ledger.table());
    }
    Ok(ExitCode::SUCCESS)
}

fn run_sweep(root: &DataRoot, args: SweepArgs) -> Result<ExitCode> {
    use flexvln::run::sweep::{self, SweepOptions};
    let mut opts = match (&args.resume, &args.file) {
        (Some(dir), _) => SweepOptions::resuming(dir)?,
        (None, Some(file)) => {
            let out = match &args.out {
                Some(o) => o.clone(),
                None => PathBuf::from("runs").join(sweep::Sweep::load(file)?.name),
            };
            SweepOptions {
                file: file.clone(),
                out,
                limit: args.limit,
                shard: shard_of(args.shard.as_deref())?,
                ..Default::default()
            }
        }
        (None, None) => anyhow::bail!("give SWEEP.toml or --resume SWEEP_DIR"),
    };
    opts.concurrency = args.concurrency;
    opts.max_usd = args.max_usd;
    opts.base = args.base.clone();
    opts.progress = std::io::IsTerminal::is_terminal(&std::io::stderr());
    if args.dry_run {
        let (s, rows) = sweep::plan(root, &opts)?;
        if args.json {
            println!("{}", serde_json::json!({"name": s.name, "out": opts.out, "runs": rows}));
        } else {
            println!("sweep `{}`: {} runs -> {}", s.name, rows.len(), opts.out.display());
            print!("{}", sweep::plan_table(&rows));
            let models: Vec<String> = s.llm.models.iter().map(|(k, m)| format!("{k} ({})", m.model)).collect();
            println!(
                "one gateway for all runs: {}; cache {:?} at {}",
                models.join(", "),
                s.llm.cache.mode,
                s.llm.cache.dir.display()
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let s = sweep::sweep(root, &opts)?;
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        println!(
            "sweep `{}`: {} runs in {:.1} s -> {} ({} calls to the provider this session)",
            s.name,
            s.rows.len(),
            s.wall_s,
            s.out.display(),
            s.provider_calls
        );
        print!("{}", s.table());
    }
    let incomplete = s.rows.iter().any(|r| r.status == "stopped" || r.status == "failed");
    Ok(if incomplete {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// `metrics.json` for people: the values on one line, their intervals (`ci`) on the next.
fn print_metrics(metrics: &serde_json::Value) {
    let mut values = metrics.clone();
    let ci = values.as_object_mut().and_then(|m| m.remove("ci"));
    println!("metrics: {values}");
    let Some(ci) = ci.as_ref().and_then(|c| c.as_object()) else {
        return;
    };
    let cells: Vec<String> = ci
        .iter()
        .filter_map(|(k, v)| Some(format!("{k} [{:.2}, {:.2}]", v["lo"].as_f64()?, v["hi"].as_f64()?)))
        .collect();
    if let Some(first) = ci.values().next() {
        println!(
            "{} % intervals (bootstrap over {}, docs/statistics.md): {}",
            stats::fmt_level(first["level"].as_f64().unwrap_or(0.95)),
            if first["method"] == "scans" {
                format!("{} scans", first["clusters"])
            } else {
                format!("{} episodes", first["episodes"])
            },
            cells.join(", ")
        );
    }
}

/// `--ci` values.
fn ci_method() -> impl clap::builder::TypedValueParser<Value = CiMethod> {
    use clap::builder::{PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new(CiMethod::NAMES).map(|s| s.parse().unwrap_or_default())
}

/// `--agent` values of `flexvln baseline`.
fn baseline_agent() -> impl clap::builder::TypedValueParser<Value = BaselineAgent> {
    use clap::builder::{PossibleValuesParser, TypedValueParser};
    PossibleValuesParser::new(["shortest", "random"]).map(|s| match s.as_str() {
        "shortest" => BaselineAgent::Shortest,
        _ => BaselineAgent::Random,
    })
}

/// `--shard I/N`, else the array-job environment of Slurm or Kubernetes.
fn shard_of(flag: Option<&str>) -> Result<Option<(usize, usize)>> {
    let parse = |s: &str| -> Result<(usize, usize)> {
        let (i, n) = s
            .split_once('/')
            .with_context(|| format!("--shard {s}: expected I/N, e.g. 0/4"))?;
        Ok((
            i.trim()
                .parse()
                .with_context(|| format!("--shard {s}: I is not a number"))?,
            n.trim()
                .parse()
                .with_context(|| format!("--shard {s}: N is not a number"))?,
        ))
    };
    if let Some(f) = flag {
        return parse(f).map(Some);
    }
    let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    if let (Some(i), Some(n)) = (var("SLURM_ARRAY_TASK_ID"), var("SLURM_ARRAY_TASK_COUNT")) {
        return parse(&format!("{i}/{n}")).map(Some);
    }
    if let (Some(i), Some(n)) = (var("JOB_COMPLETION_INDEX"), var("FLEXVLN_SHARD_COUNT")) {
        return parse(&format!("{i}/{n}")).map(Some);
    }
    Ok(None)
}

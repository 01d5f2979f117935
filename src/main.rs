//! The `flexvln` command line. Library code lives in `flexvln::*`; this file only parses
//! arguments, sets up logging and prints results.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use flexvln::agent::baseline::{self, BaselineAgent};
use flexvln::benchmark::score::{score_file, ScoreOptions, ScoreReport, ScoringContext};
use flexvln::benchmark::{datasets, metrics, submission, DatasetKind};
use flexvln::datadir::DataRoot;

#[derive(Parser)]
#[command(name = "flexvln", version, about = "Run and evaluate the FlexVLN agent for Vision-and-Language Navigation")]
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
        cmd: flexvln::data::cli::DataCommand,
    },
    /// Score a submission file in the official format against a split
    Score(ScoreArgs),
    /// Write a baseline submission (shortest-path oracle or seeded random walk)
    Baseline(BaselineArgs),
    /// Print a split's episodes as JSON lines (what the loaders built, e.g. CVDN-target)
    Episodes(EpisodesArgs),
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
    /// The submission file
    file: PathBuf,
}

#[derive(Args)]
struct BaselineArgs {
    /// Which baseline agent
    #[arg(long, value_enum)]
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

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn,flexvln=info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    let root = DataRoot::resolve(cli.data_dir.as_deref());
    tracing::debug!(root = %root.path().display(), source = %root.source(), "data root");
    match cli.command {
        Command::Data { cmd } => Ok(flexvln::data::cli::run(cmd, &root)?),
        Command::Score(args) => score(&root, args),
        Command::Baseline(args) => run_baseline(&root, args),
        Command::Episodes(args) => episodes(&root, args),
    }
}

fn load_context(root: &DataRoot, split: &SplitArgs) -> Result<ScoringContext> {
    let t = std::time::Instant::now();
    let ctx = ScoringContext::load(root, split.dataset, &split.split)
        .with_context(|| format!("loading {} {} from {}", split.dataset, split.split, root.path().display()))?;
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
    let ctx = load_context(root, &args.split)?;
    let opts = ScoreOptions { expand: args.expand, allow_missing: args.allow_missing };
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
        writeln!(stdout, "{}", serde_json::to_string(&report.to_json())?)?;
    } else {
        write!(stdout, "{}", render_table(&report))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn render_table(r: &ScoreReport) -> String {
    let mut s = format!("{} {}: {} episodes", r.dataset, r.split, r.episodes);
    if r.episodes != r.total {
        s.push_str(&format!(" of {} ({:.1}% coverage)", r.total, 100.0 * r.episodes as f64 / r.total.max(1) as f64));
    }
    if r.reconstructed {
        s.push_str(" [reconstructed: CVDN-target rebuilt from NDH by flexvln]");
    }
    s.push('\n');
    let keys: Vec<&str> = r.dataset.metric_keys().iter().copied().filter(|k| r.summary.get(k).is_some()).collect();
    let header: Vec<String> = keys.iter().map(|k| format!("{:>8}", k.to_uppercase())).collect();
    let values: Vec<String> = keys.iter().map(|k| format!("{:>8.2}", r.summary.get(k).unwrap_or(f64::NAN))).collect();
    s.push_str(&header.join(" "));
    s.push('\n');
    s.push_str(&values.join(" "));
    s.push('\n');
    let units: Vec<&str> = keys.iter().map(|k| if metrics::is_percentage(k) { "%" } else { "m" }).collect();
    s.push_str(&format!("(units: {})\n", keys.iter().zip(&units).map(|(k, u)| format!("{k} {u}")).collect::<Vec<_>>().join(", ")));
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
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = dir.join(format!(".{}.tmp", path.file_name().and_then(|n| n.to_str()).unwrap_or("out")));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

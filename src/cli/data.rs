//! clap types and runner for `flexvln data <fetch|check>`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use flexvln::data::{
    check, fetch, DataError, FetchOptions, Group, BASE_URL_ENV, DEFAULT_BASE_URL, DEFAULT_CONCURRENCY,
};
use flexvln::datadir::DataRoot;

/// `--only` values: the groups' names (and their descriptions in `--help`).
fn group() -> impl TypedValueParser<Value = Group> {
    PossibleValuesParser::new([
        PossibleValue::new("connectivity").help("Matterport3D navigation graphs (90 scans), scans.txt, README.md"),
        PossibleValue::new("reverie").help("REVERIE splits (v1 and data_v2) and the merged BBoxes.json"),
        PossibleValue::new("r2r").help("R2R splits"),
        PossibleValue::new("cvdn").help("CVDN / NDH validation splits and scans_dialog.txt"),
        PossibleValue::new("mp3d_meta")
            .alias("mp3d-meta")
            .help("Matterport3D metadata (category mappings, CVDN resources)"),
        PossibleValue::new("soon").help("SOON annotations (not downloadable; placed by the user)"),
    ])
    // Every possible value names a group (`mp3d-meta` too).
    .map(|s| s.parse::<Group>().unwrap_or(Group::Connectivity))
}

/// `flexvln data ...`
#[derive(Debug, Clone, clap::Subcommand)]
pub enum DataCommand {
    /// Download the benchmark annotations from their upstream GitHub repositories
    /// (pinned commits), verify their SHA-256 sums and place them in the data root.
    Fetch(FetchArgs),
    /// Verify the files of the data root against the built-in SHA-256 sums and
    /// validate any SOON files placed there.
    Check(CheckArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct FetchArgs {
    /// Only these groups (comma-separated). Fetching reverie also fetches connectivity.
    #[arg(long, value_parser = group(), value_delimiter = ',', value_name = "GROUP,...")]
    pub only: Vec<Group>,
    /// Download base URL; a file's URL is {base-url}/{repo}/{commit}/{path}.
    #[arg(long, env = BASE_URL_ENV, default_value = DEFAULT_BASE_URL, value_name = "URL")]
    pub base_url: String,
    /// Directory to write into [default: the resolved data root].
    #[arg(long, value_name = "DIR")]
    pub dest: Option<PathBuf>,
    /// Number of downloads in flight.
    #[arg(long, default_value_t = DEFAULT_CONCURRENCY, value_name = "N",
          value_parser = parse_concurrency)]
    pub concurrency: usize,
    /// Retries per file after connection errors, dropped connections, HTTP 429 or 5xx.
    #[arg(long, default_value_t = 5, value_name = "N")]
    pub retries: u32,
    /// Do not show the progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

#[derive(Debug, Clone, clap::Args)]
pub struct CheckArgs {
    /// Only these groups (comma-separated).
    #[arg(long, value_parser = group(), value_delimiter = ',', value_name = "GROUP,...")]
    pub only: Vec<Group>,
    /// Print the report as a JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn parse_concurrency(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=256).contains(&n) => Ok(n),
        _ => Err(format!("'{s}' is not a number from 1 to 256")),
    }
}

/// Run a `data` subcommand against `root`. Prints the summary (fetch) or table
/// (check) to stdout; returns a failing exit code when any file failed / is missing,
/// corrupt or invalid.
pub fn run(cmd: DataCommand, root: &DataRoot) -> Result<ExitCode, DataError> {
    match cmd {
        DataCommand::Fetch(a) => {
            let mut opts = FetchOptions::new(a.dest.unwrap_or_else(|| root.path().to_path_buf()));
            opts.only = (!a.only.is_empty()).then_some(a.only);
            opts.base_url = a.base_url;
            opts.concurrency = a.concurrency;
            opts.retries = a.retries;
            opts.quiet = a.quiet;
            let report = fetch(&opts)?;
            print!("{report}");
            Ok(if report.is_success() {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        DataCommand::Check(a) => {
            let only = (!a.only.is_empty()).then_some(a.only);
            let report = check(root, only.as_deref());
            if a.json {
                let text = serde_json::to_string_pretty(&report.to_json())
                    .map_err(|e| DataError::Setup(format!("cannot serialise the report: {e}")))?;
                println!("{text}");
            } else {
                print!("{report}");
            }
            Ok(if report.is_ok() {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Top {
        #[command(subcommand)]
        cmd: DataCommand,
    }

    #[test]
    fn parses_flags() {
        let t = Top::try_parse_from([
            "x",
            "fetch",
            "--only",
            "cvdn,mp3d_meta",
            "--base-url",
            "http://127.0.0.1:1",
            "--concurrency",
            "4",
            "-q",
        ])
        .unwrap();
        let DataCommand::Fetch(a) = t.cmd else {
            panic!("not fetch")
        };
        assert_eq!(a.only, vec![Group::Cvdn, Group::Mp3dMeta]);
        assert_eq!(a.base_url, "http://127.0.0.1:1");
        assert_eq!(a.concurrency, 4);
        assert!(a.quiet);
        assert!(Top::try_parse_from(["x", "fetch", "--only", "nope"]).is_err());
        assert!(Top::try_parse_from(["x", "fetch", "--concurrency", "0"]).is_err());
        let t = Top::try_parse_from(["x", "check", "--json", "--only", "soon"]).unwrap();
        let DataCommand::Check(c) = t.cmd else {
            panic!("not check")
        };
        assert!(c.json);
        assert_eq!(c.only, vec![Group::Soon]);
    }
}

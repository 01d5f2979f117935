//! The shipped Slurm job files (`scripts/slurm/`) on a real single-node Slurm cluster that the
//! test starts on loopback: munged with its own key, slurmctld and slurmd from a generated
//! slurm.conf with private ports and state, spool and log directories (no accounting, so
//! `squeue`/`scontrol`, not `sacct`). Four shards of REVERIE val_unseen against the loopback
//! mock merge into the unsharded run's metrics; a task cancelled mid-run with `scancel` and
//! submitted again resumes its shard, and every episode is merged exactly once.
//!
//! Needs Debian's `slurm-wlm` and `munge` (scripts/test.sh installs them) and root (slurmd
//! runs the jobs as their user and must be able to switch to it).

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::shared_data;

const HOW: &str = "run scripts/test.sh (it installs Debian's slurm-wlm and munge), or apt-get install slurm-wlm munge";

fn have(program: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {program}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

fn sigterm(pid: u32) {
    // SAFETY: kill(2) on a pid this test started.
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
}

fn sigkill(pid: u32) {
    // SAFETY: kill(2) on a pid this test started (or that its cluster started for it).
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let t = Instant::now();
    while !ok() {
        assert!(t.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Processes whose environment names this cluster's slurm.conf: the daemons, the slurmstepd
/// processes slurmd forks, the job scripts and what they run.
fn processes_of(conf: &Path) -> Vec<(u32, String)> {
    let want = format!("SLURM_CONF={}", conf.display());
    let mut found = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return found;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
            continue;
        };
        if pid == std::process::id() {
            continue;
        }
        let Ok(env) = std::fs::read(e.path().join("environ")) else {
            continue;
        };
        if env.split(|b| *b == 0).any(|v| v == want.as_bytes()) {
            let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
            found.push((pid, comm.trim().to_string()));
        }
    }
    found
}

/// A single-node Slurm cluster on loopback, stopped (with every process it started) on drop.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
    daemons: Vec<(&'static str, Child)>,
    /// From the first daemon started to the node answering `idle`.
    setup: Duration,
}

impl Cluster {
    fn start() -> Cluster {
        for p in [
            "munged",
            "mungekey",
            "slurmctld",
            "slurmd",
            "sbatch",
            "squeue",
            "scontrol",
            "scancel",
            "sinfo",
        ] {
            assert!(have(p), "Slurm is not installed ({p} not found): {HOW}");
        }
        // SAFETY: geteuid has no preconditions.
        assert_eq!(
            unsafe { libc::geteuid() },
            0,
            "the Slurm test runs slurmd, which must run as root"
        );
        let started = Instant::now();
        let dir = tempfile::Builder::new().prefix("flexvln-slurm").tempdir().unwrap();
        let d = &dir.path().to_path_buf();
        let munge = d.join("munge");
        for sub in ["munge", "state", "spool", "log"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        // munged wants its socket's directory (and those above it) searchable by everyone.
        use std::os::unix::fs::PermissionsExt;
        for p in [d, munge.as_path()] {
            std::fs::set_permissions(p, std::fs::Permissions::from_mode(0o755)).unwrap();
        }
        let key = munge.join("munge.key");
        let o = Command::new("mungekey")
            .arg("--create")
            .arg(format!("--keyfile={}", key.display()))
            .output()
            .unwrap();
        assert!(o.status.success(), "mungekey: {}", String::from_utf8_lossy(&o.stderr));
        let socket = munge.join("munge.socket");
        let mut cluster = Cluster {
            conf: d.join("slurm.conf"),
            dir,
            daemons: Vec::new(),
            setup: Duration::ZERO,
        };
        let munged = Command::new("munged")
            .arg("--foreground")
            .arg(format!("--socket={}", socket.display()))
            .arg(format!("--key-file={}", key.display()))
            .arg(format!("--pid-file={}", munge.join("munged.pid").display()))
            .arg(format!("--seed-file={}", munge.join("munged.seed").display()))
            .arg(format!("--log-file={}", munge.join("munged.log").display()))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        cluster.daemons.push(("munged", munged));
        wait_for("munged's socket", Duration::from_secs(20), || {
            cluster.check_alive();
            socket.exists()
        });

        let port = || std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let (a, b) = (port(), port());
        let (ctld_port, slurmd_port) = (a.local_addr().unwrap().port(), b.local_addr().unwrap().port());
        drop((a, b));
        let o = Command::new("hostname").arg("-s").output().unwrap();
        let host = String::from_utf8_lossy(&o.stdout).trim().to_string();
        assert!(!host.is_empty(), "hostname -s printed nothing");
        let p = |s: &str| d.join(s).display().to_string();
        // Four CPUs on the node whatever the machine has (config_overrides), so the four
        // shards run at once: they mostly wait on the rate limit and the mock.
        let conf = format!(
            "ClusterName=flexvlntest\n\
             SlurmctldHost={host}(127.0.0.1)\n\
             SlurmctldPort={ctld_port}\n\
             SlurmdPort={slurmd_port}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             AuthType=auth/munge\n\
             CredType=cred/munge\n\
             AuthInfo=socket={socket}\n\
             StateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={ctld_pid}\n\
             SlurmdPidFile={slurmd_pid}\n\
             SlurmctldLogFile={ctld_log}\n\
             SlurmdLogFile={slurmd_log}\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             MpiDefault=none\n\
             SchedulerType=sched/backfill\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             SlurmdParameters=config_overrides\n\
             ReturnToService=2\n\
             MinJobAge=3600\n\
             KillWait=5\n\
             AccountingStorageType=accounting_storage/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             JobCompType=jobcomp/none\n\
             NodeName={host} NodeAddr=127.0.0.1 CPUs=4 State=UNKNOWN\n\
             PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            socket = socket.display(),
            state = p("state"),
            spool = p("spool"),
            ctld_pid = p("slurmctld.pid"),
            slurmd_pid = p("slurmd.pid"),
            ctld_log = p("log/slurmctld.log"),
            slurmd_log = p("log/slurmd.log"),
        );
        std::fs::write(&cluster.conf, conf).unwrap();
        for (name, args) in [("slurmctld", &["-D", "-i"][..]), ("slurmd", &["-D"][..])] {
            let child = Command::new(name)
                .args(args)
                .env("SLURM_CONF", &cluster.conf)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .unwrap();
            cluster.daemons.push((name, child));
        }
        wait_for("the node to be idle (sinfo)", Duration::from_secs(60), || {
            cluster.check_alive();
            let o = cluster.cmd("sinfo").args(["-h", "-o", "%T"]).output().unwrap();
            String::from_utf8_lossy(&o.stdout).trim() == "idle"
        });
        cluster.setup = started.elapsed();
        cluster
    }

    /// A daemon that died: fail with its log.
    fn check_alive(&mut self) {
        let dir = self.dir.path().to_path_buf();
        for (name, child) in &mut self.daemons {
            if let Ok(Some(status)) = child.try_wait() {
                let log = match *name {
                    "munged" => dir.join("munge/munged.log"),
                    other => dir.join(format!("log/{other}.log")),
                };
                panic!(
                    "{name} exited ({status}); its log {}:\n{}",
                    log.display(),
                    std::fs::read_to_string(&log).unwrap_or_default()
                );
            }
        }
    }

    /// A Slurm client command for this cluster.
    fn cmd(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn run(&self, program: &str, args: &[&str]) -> String {
        let o = self.cmd(program).args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{program} {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    /// Whether `squeue` still lists the job (pending, running or completing).
    fn queued(&self, job: &str) -> bool {
        let o = self.cmd("squeue").args(["-h", "-j", job, "-o", "%i"]).output().unwrap();
        // squeue fails on a job id it has forgotten; that job is not queued either.
        o.status.success() && !String::from_utf8_lossy(&o.stdout).trim().is_empty()
    }

    fn wait_done(&mut self, job: &str, timeout: Duration) {
        let t = Instant::now();
        while self.queued(job) {
            self.check_alive();
            assert!(
                t.elapsed() < timeout,
                "job {job} still queued after {timeout:?}:\n{}",
                self.run("squeue", &[])
            );
            std::thread::sleep(Duration::from_millis(300));
        }
    }

    /// `scontrol -o show job`: one map per job (or array task).
    fn jobs(&self, job: &str) -> Vec<BTreeMap<String, String>> {
        self.run("scontrol", &["-o", "show", "job", job])
            .lines()
            .map(|l| {
                l.split_whitespace()
                    .filter_map(|kv| kv.split_once('='))
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect()
            })
            .collect()
    }

    fn stop(&mut self) {
        if self.daemons.is_empty() {
            return;
        }
        // Cancel whatever is left, let slurmd reap it, then the daemons.
        let _ = self.cmd("scancel").args(["--quiet", "-u", "root"]).status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(15) {
            let o = self.cmd("squeue").args(["-h"]).output();
            if o.map(|o| o.stdout.is_empty()).unwrap_or(true) {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        for (_, child) in self.daemons.iter_mut().rev() {
            sigterm(child.id());
        }
        for (_, child) in self.daemons.iter_mut().rev() {
            let t = Instant::now();
            while !matches!(child.try_wait(), Ok(Some(_))) && t.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
        self.daemons.clear();
        // Anything that outlived its daemon (a slurmstepd, a job's process) goes too.
        for (pid, _) in processes_of(&self.conf) {
            sigkill(pid);
        }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `flexvln llm mock-server --flexvln` as a process, killed on drop.
struct Mock {
    child: Child,
    url: String,
}

impl Mock {
    fn start(latency_ms: u64) -> Mock {
        let mut child = Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args([
                "llm",
                "mock-server",
                "--flexvln",
                "--latency-ms",
                &latency_ms.to_string(),
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line.trim().to_string();
        assert!(url.starts_with("http://127.0.0.1:"), "mock-server printed {line:?}");
        Mock { child, url }
    }
}

impl Drop for Mock {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const SHARDS: usize = 4;
const LIMIT: &str = "40";

fn read_json(p: &Path) -> Value {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn episode_ids(run: &Path) -> Vec<String> {
    std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .map(|v| v["instr_id"].as_str().unwrap_or_default().to_string())
        .collect()
}

/// `scontrol`'s RunTime (`[D-]HH:MM:SS`) in seconds.
fn run_time_s(t: &str) -> u64 {
    let (days, hms) = t.split_once('-').unwrap_or(("0", t));
    let parts: Vec<u64> = hms.split(':').map(|x| x.parse().unwrap_or(0)).collect();
    days.parse::<u64>().unwrap_or(0) * 86400 + parts.iter().fold(0, |acc, x| acc * 60 + x)
}

/// A sweep directory's submission through the shipped `scripts/slurm/submit.sh`.
struct Submission {
    array: String,
    merge: String,
}

fn submit(cluster: &Cluster, env: &[(&str, String)]) -> Submission {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut c = cluster.cmd("bash");
    c.arg(root.join("scripts/slurm/submit.sh")).current_dir(root);
    for (k, v) in env {
        c.env(k, v);
    }
    let o = c.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "submit.sh: {}{stdout}",
        String::from_utf8_lossy(&o.stderr)
    );
    let id = |what: &str| {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(what))
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|| panic!("submit.sh printed no `{what}` line: {stdout}"))
    };
    Submission {
        array: id("array "),
        merge: id("merge "),
    }
}

fn logs(out: &Path) -> String {
    let mut text = String::new();
    if let Ok(dir) = std::fs::read_dir(out.join("logs")) {
        let mut files: Vec<PathBuf> = dir.flatten().map(|e| e.path()).collect();
        files.sort();
        for f in files {
            text += &format!(
                "--- {}\n{}",
                f.display(),
                std::fs::read_to_string(&f).unwrap_or_default()
            );
        }
    }
    text
}

/// The array's tasks that ended, by index: (state, exit code, run time in s).
fn tasks(cluster: &Cluster, array: &str) -> BTreeMap<usize, (String, String, u64)> {
    cluster
        .jobs(array)
        .into_iter()
        .filter_map(|j| {
            let i = j.get("ArrayTaskId")?.parse().ok()?;
            Some((
                i,
                (
                    j.get("JobState").cloned().unwrap_or_default(),
                    j.get("ExitCode").cloned().unwrap_or_default(),
                    run_time_s(j.get("RunTime").map(String::as_str).unwrap_or("0")),
                ),
            ))
        })
        .collect()
}

#[test]
#[ignore = "needs Slurm: run scripts/test.sh"]
fn slurm_array_shards_merge_into_the_unsharded_run_and_a_cancelled_task_resumes() {
    let data = shared_data();
    let work = tempfile::Builder::new().prefix("flexvln-slurm-runs").tempdir().unwrap();
    let w = work.path();
    // The shipped experiment, with the response cache off so that every run really calls.
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/reverie_val_unseen_gpt4o_mini_openai.toml");
    let text = std::fs::read_to_string(&shipped).unwrap();
    assert!(
        text.contains("mode = \"read-write\""),
        "{}: no cache mode to turn off",
        shipped.display()
    );
    let config = w.join("reverie_val_unseen_gpt4o_mini_openai.toml");
    std::fs::write(&config, text.replace("mode = \"read-write\"", "mode = \"off\"")).unwrap();
    let bin = env!("CARGO_BIN_EXE_flexvln");
    let eval_args = "--concurrency 2";

    // The unsharded reference run, against a fast mock.
    let fast = Mock::start(0);
    let t = Instant::now();
    let single = w.join("single");
    let o = Command::new(bin)
        .args(["--data-dir", data.to_str().unwrap(), "eval", "--config"])
        .arg(&config)
        .arg("--out")
        .arg(&single)
        .args(["--limit", LIMIT, "--concurrency", "2"])
        .env("OPENAI_BASE_URL", &fast.url)
        .env("OPENAI_API_KEY", "sk-test-not-a-key")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let single_s = t.elapsed().as_secs_f64();
    let want = read_json(&single.join("metrics.json"));
    assert_eq!(want["episodes"].as_u64(), Some(40), "{want}");

    let mut cluster = Cluster::start();
    let env = |out: &Path, mock: &Mock| -> Vec<(&'static str, String)> {
        vec![
            ("FLEXVLN_CONFIG", config.display().to_string()),
            ("FLEXVLN_OUT", out.display().to_string()),
            ("FLEXVLN_SHARDS", SHARDS.to_string()),
            ("FLEXVLN_BIN", bin.to_string()),
            ("FLEXVLN_SELECT", format!("--limit {LIMIT}")),
            ("FLEXVLN_EVAL_ARGS", eval_args.to_string()),
            ("FLEXVLN_SBATCH_ARGS", "--cpus-per-task=1".to_string()),
            ("FLEXVLN_DATA", data.display().to_string()),
            ("OPENAI_BASE_URL", mock.url.clone()),
            ("OPENAI_API_KEY", "sk-test-not-a-key".to_string()),
            ("RUST_LOG", "warn".to_string()),
        ]
    };

    // 1. Four shards as an array job, merged by the dependent job.
    let out = w.join("sharded");
    let t = Instant::now();
    let sub = submit(&cluster, &env(&out, &fast));
    cluster.wait_done(&sub.array, Duration::from_secs(600));
    cluster.wait_done(&sub.merge, Duration::from_secs(300));
    let total_s = t.elapsed().as_secs_f64();
    let done = tasks(&cluster, &sub.array);
    assert_eq!(done.len(), SHARDS, "{done:?}\n{}", logs(&out));
    for (i, (state, code, _)) in &done {
        assert!(
            state == "COMPLETED" && code == "0:0",
            "task {i}: {state} {code}\n{}",
            logs(&out)
        );
    }
    let merge = &cluster.jobs(&sub.merge)[0];
    assert_eq!(merge["JobState"], "COMPLETED", "{merge:?}\n{}", logs(&out));
    let merged = read_json(&out.join("merged/metrics.json"));
    assert_eq!(merged, want, "the merged metrics equal the unsharded run's");
    let ids = episode_ids(&out.join("merged"));
    assert_eq!(ids.len(), 40);
    assert_eq!(
        ids.iter().collect::<BTreeSet<_>>(),
        episode_ids(&single).iter().collect::<BTreeSet<_>>()
    );
    for i in 0..SHARDS {
        let m = read_json(&out.join(format!("shard-{i}/manifest.json")));
        assert_eq!(m["shard"], serde_json::json!({"index": i, "count": SHARDS}));
    }
    let per_shard: Vec<u64> = done.values().map(|(_, _, s)| *s).collect();
    eprintln!(
        "slurm: cluster up in {:.1} s; unsharded run {single_s:.1} s; {SHARDS} shards {per_shard:?} s each, \
         {total_s:.1} s from submission to merged",
        cluster.setup.as_secs_f64()
    );
    eprintln!("slurm: single {want}\nslurm: merged {merged}");

    // 2. Against a slow mock, one task cancelled mid-run, its index submitted again.
    let slow = Mock::start(300);
    let out = w.join("cancelled");
    let t = Instant::now();
    let sub = submit(&cluster, &env(&out, &slow));
    let victim = 1;
    let victim_dir = out.join(format!("shard-{victim}"));
    wait_for("shard 1 to record 3 episodes", Duration::from_secs(300), || {
        episode_ids(&victim_dir).len() >= 3
    });
    cluster.run("scancel", &[&format!("{}_{victim}", sub.array)]);
    cluster.wait_done(&sub.array, Duration::from_secs(600));
    cluster.wait_done(&sub.merge, Duration::from_secs(60));
    let first = tasks(&cluster, &sub.array);
    assert_eq!(first[&victim].0, "CANCELLED", "{first:?}");
    let recorded = episode_ids(&victim_dir).len();
    assert!(
        (3..10).contains(&recorded),
        "the task was cancelled mid-run: {recorded} of its 10 episodes recorded"
    );
    for (i, (state, _, _)) in &first {
        if *i != victim {
            assert_eq!(state, "COMPLETED", "task {i}\n{}", logs(&out));
        }
    }
    // The merge never ran (its dependency cannot be met) and wrote nothing.
    let merge = &cluster.jobs(&sub.merge)[0];
    assert_eq!(merge["JobState"], "CANCELLED", "{merge:?}");
    assert!(!out.join("merged").exists());

    let mut again = env(&out, &slow);
    again.push(("FLEXVLN_ARRAY", victim.to_string()));
    let sub2 = submit(&cluster, &again);
    cluster.wait_done(&sub2.array, Duration::from_secs(600));
    cluster.wait_done(&sub2.merge, Duration::from_secs(300));
    let resumed_s = t.elapsed().as_secs_f64();
    let second = tasks(&cluster, &sub2.array);
    assert_eq!(
        second.get(&victim).map(|t| (t.0.as_str(), t.1.as_str())),
        Some(("COMPLETED", "0:0")),
        "{second:?}\n{}",
        logs(&out)
    );
    let log = logs(&out);
    assert!(log.contains("has a manifest: resuming it"), "{log}");
    let merge = &cluster.jobs(&sub2.merge)[0];
    assert_eq!(merge["JobState"], "COMPLETED", "{merge:?}\n{log}");
    let ids = episode_ids(&out.join("merged"));
    let unique: BTreeSet<&String> = ids.iter().collect();
    assert_eq!((ids.len(), unique.len()), (40, 40), "every episode exactly once");
    let m = read_json(&out.join("merged/manifest.json"));
    assert_eq!(m["missing_episodes"], serde_json::json!([]));
    let resumed = read_json(&out.join("merged/metrics.json"));
    assert_eq!(resumed, want, "the metrics equal the unsharded run's");
    eprintln!("slurm: merged after the cancel and resume {resumed}");
    eprintln!(
        "slurm: slow mock (300 ms a call): task {victim} cancelled with {recorded} of 10 episodes recorded, \
         resubmitted and resumed ({} s); {resumed_s:.1} s from the first submission to merged",
        second[&victim].2
    );

    // 3. The cluster stops with everything it started.
    let conf = cluster.conf.clone();
    cluster.stop();
    let left = processes_of(&conf);
    assert!(left.is_empty(), "processes left behind: {left:?}");
}

/// The job scripts' own logic, without Slurm: which `flexvln` command a task runs (a fake
/// binary records its arguments), and what they refuse.
#[test]
fn the_array_task_starts_or_resumes_its_shard_and_the_merge_refuses_partial_sets() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fake = d.join("flexvln");
    // Records its arguments; `eval --out DIR` leaves a manifest as a real start would.
    std::fs::write(
        &fake,
        "#!/bin/sh\necho \"$@\" >> \"$FAKE_LOG\"\n\
         while [ $# -gt 0 ]; do [ \"$1\" = --out ] && mkdir -p \"$2\" && echo '{}' > \"$2/manifest.json\"; shift; done\n",
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let config = d.join("exp.toml");
    std::fs::write(&config, "").unwrap();
    let log = d.join("calls.log");
    let task = |vars: &[(&str, &str)]| {
        let mut c = Command::new("bash");
        c.arg(root.join("scripts/slurm/eval_array.sbatch"))
            .env("SLURM_SUBMIT_DIR", d)
            .env("FLEXVLN_BIN", &fake)
            .env("FLEXVLN_CONFIG", "exp.toml")
            .env("FLEXVLN_OUT", d.join("out"))
            .env("FLEXVLN_SELECT", "--limit 40")
            .env("FLEXVLN_EVAL_ARGS", "--concurrency 2")
            .env("FAKE_LOG", &log)
            .env("SLURM_JOB_ID", "7");
        for (k, v) in vars {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    let calls = || std::fs::read_to_string(&log).unwrap_or_default();
    let whole = [
        ("SLURM_ARRAY_TASK_ID", "2"),
        ("SLURM_ARRAY_TASK_MIN", "0"),
        ("SLURM_ARRAY_TASK_MAX", "3"),
        ("SLURM_ARRAY_TASK_COUNT", "4"),
    ];
    // The first attempt starts shard 2 of 4 (N from the whole array), with an absolute config.
    let o = task(&whole);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = d.join("out");
    assert_eq!(
        calls().trim(),
        format!(
            "eval --config {} --shard 2/4 --out {}/shard-2 --limit 40 --concurrency 2",
            config.display(),
            out.display()
        )
    );
    // Requeued, or resubmitted alone (a count of 1): it resumes, with the selection left to
    // the manifest.
    std::fs::remove_file(&log).unwrap();
    let alone = [
        ("SLURM_ARRAY_TASK_ID", "2"),
        ("SLURM_ARRAY_TASK_MIN", "2"),
        ("SLURM_ARRAY_TASK_MAX", "2"),
        ("SLURM_ARRAY_TASK_COUNT", "1"),
    ];
    let o = task(&[&alone[..], &[("FLEXVLN_SHARDS", "4")]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        calls().trim(),
        format!("eval --resume {}/shard-2 --concurrency 2", out.display())
    );
    // A resubmitted subset does not say N: refused, and so is an index past N.
    std::fs::remove_file(&log).unwrap();
    let o = task(&alone);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("set FLEXVLN_SHARDS"));
    let o = task(&[&whole[..], &[("FLEXVLN_SHARDS", "2")]].concat());
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not below FLEXVLN_SHARDS=2"));
    let o = task(&[("FLEXVLN_SHARDS", "4")]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("not an array task"));
    assert_eq!(calls(), "", "nothing ran");

    // The merge: a shard without a run, or an existing merge, is refused before flexvln runs.
    let merge = |shards: &str| {
        Command::new("bash")
            .arg(root.join("scripts/slurm/merge.sbatch"))
            .env("SLURM_SUBMIT_DIR", d)
            .env("FLEXVLN_BIN", &fake)
            .env("FLEXVLN_OUT", &out)
            .env("FLEXVLN_SHARDS", shards)
            .env("FAKE_LOG", &log)
            .output()
            .unwrap()
    };
    let o = merge("4");
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("shard-0 has no run"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::create_dir_all(out.join("merged")).unwrap();
    let o = merge("4");
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("merged exists"));
    assert_eq!(calls(), "", "flexvln merge never ran");
}

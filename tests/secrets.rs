//! Provenance and secrets, through the real `flexvln` binary: a key planted in a `base_url`
//! (userinfo and query) or in a broken experiment file never reaches the manifest, a file of
//! the run, stdout or stderr; the manifest's git revision is the build's; control characters
//! in ids are printed escaped. The tests that run `eval` need the shared data and are
//! `#[ignore]`d (scripts/test.sh runs them).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use flexvln::llm::mock::{MockConfig, MockServer, Responder};

use crate::support::{shared_data, stderr, stdout};

const USERINFO_KEY: &str = "sk-userinfo-PLANTED0123456789abcdef";
const QUERY_KEY: &str = "sk-query-PLANTED0123456789abcdef";
const TOML_KEY: &str = "sk-toml-PLANTED0123456789abcdef";

/// An experiment on REVERIE val_unseen whose every role is model `m` at `base_url`.
fn write_exp(dir: &Path, base_url: &str) -> PathBuf {
    let p = dir.join("exp.toml");
    std::fs::write(
        &p,
        format!(
            "[llm.models.m]\nbase_url = \"{base_url}\"\nmodel = \"mock-model\"\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\nmode = \"off\"\n\
             [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 2\n"
        ),
    )
    .unwrap();
    p
}

/// `flexvln <args>` run from `cwd` with every log level on, where git cannot find a
/// repository (so nothing can be read from a working tree at run time).
fn flexvln_in(cwd: &Path, args: &[&str]) -> Output {
    let no_repo = cwd.join("not-a-repo");
    std::fs::create_dir_all(&no_repo).unwrap();
    Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args(args)
        .current_dir(cwd)
        .env_remove("FLEXVLN_DATA")
        .env("RUST_LOG", "debug,flexvln=trace")
        .env("GIT_DIR", &no_repo)
        .env("GIT_CEILING_DIRECTORIES", cwd)
        .output()
        .expect("spawn flexvln")
}

/// `flexvln --data-dir <shared data> eval --config EXP --out RUN <more>`, as [`flexvln_in`].
fn eval_in(cwd: &Path, exp: &Path, run: &Path, more: &[&str]) -> Output {
    let data = shared_data();
    let mut args = vec![
        "--data-dir",
        data.to_str().unwrap(),
        "eval",
        "--config",
        exp.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ];
    args.extend_from_slice(more);
    flexvln_in(cwd, &args)
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// No planted key in the output or in any file of `dir`.
fn assert_no_key(out: &Output, dir: &Path, keys: &[&str]) {
    let (o, e) = (stdout(out), stderr(out));
    for k in keys {
        assert!(!e.contains(k), "key {k} on stderr:\n{e}");
        assert!(!o.contains(k), "key {k} on stdout:\n{o}");
        for f in files_under(dir) {
            let bytes = std::fs::read(&f).unwrap();
            assert!(
                !String::from_utf8_lossy(&bytes).contains(k),
                "key {k} in {}",
                f.display()
            );
        }
    }
}

fn manifest(run: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap()
}

fn scripted_mock() -> MockServer {
    MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::flexvln::scripted::reply),
        ..Default::default()
    })
    .unwrap()
}

#[test]
#[ignore = "needs the shared data: run scripts/test.sh"]
fn a_key_in_base_url_is_used_but_never_stored_or_printed() {
    let server = scripted_mock();
    let dir = tempfile::tempdir().unwrap();
    let base = format!("http://user:{USERINFO_KEY}@{}/v1?api-key={QUERY_KEY}", server.addr());
    let exp = write_exp(dir.path(), &base);
    let run = dir.path().join("run");
    let out = eval_in(dir.path(), &exp, &run, &["--limit", "2"]);
    assert!(out.status.success(), "{}", stderr(&out));
    // The key was sent: the query parameter stays on the chat URL, the userinfo becomes basic auth.
    let req = &server.requests()[0];
    assert_eq!(req.path, format!("/v1/chat/completions?api-key={QUERY_KEY}"));
    assert!(req.header("authorization").is_some_and(|a| a.starts_with("Basic ")));
    // It is in no file of the run and nowhere on the terminal; the manifest shows it masked.
    let m = manifest(&run);
    let shown = m["models"]["m"]["base_url"].as_str().unwrap();
    assert_eq!(shown, format!("http://user:***@{}/v1?api-key=***", server.addr()));
    assert_eq!(m["config"]["llm"]["models"]["m"]["base_url"].as_str(), Some(shown));
    std::fs::remove_file(&exp).unwrap(); // the user's own file holds it, of course
    assert_no_key(&out, dir.path(), &[USERINFO_KEY, QUERY_KEY]);
}

#[test]
#[ignore = "needs the shared data: run scripts/test.sh"]
fn a_key_in_an_unreachable_base_url_stays_out_of_errors_logs_and_records() {
    // A port nobody listens on: every call fails with a connection error that names the URL.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = tempfile::tempdir().unwrap();
    let base = format!("http://user:{USERINFO_KEY}@127.0.0.1:{port}/v1?api-key={QUERY_KEY}");
    let exp = write_exp(dir.path(), &base);
    let run = dir.path().join("run");
    let out = eval_in(dir.path(), &exp, &run, &["--limit", "1"]);
    // The start-up check finds the endpoint unreachable before any episode (and before the
    // run directory exists); its error names the field and the endpoint, never the key.
    assert!(!out.status.success());
    let all = format!("{}{}", stderr(&out), stdout(&out));
    assert!(
        all.contains("llm.models.m.base_url") && all.contains(&format!("127.0.0.1:{port}")),
        "the error does not name the field and the endpoint:\n{all}"
    );
    assert!(!run.exists(), "no run directory for a run that could not start");
    std::fs::remove_file(&exp).unwrap();
    assert_no_key(&out, dir.path(), &[USERINFO_KEY, QUERY_KEY]);
}

#[test]
fn llm_bench_never_prints_a_key_from_base_url() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let dir = tempfile::tempdir().unwrap();
    let base = format!("http://user:{USERINFO_KEY}@127.0.0.1:{port}/v1?api-key={QUERY_KEY}");
    let exp = dir.path().join("bench.toml");
    std::fs::write(
        &exp,
        "[llm.models.m]\nmodel = \"mock-model\"\n[llm.retry]\nmax_attempts = 2\nbase_delay_ms = 1\nmax_delay_ms = 2\n",
    )
    .unwrap();
    let args = ["llm", "bench", "--config", exp.to_str().unwrap(), "--base-url", &base];
    let bench = flexvln_in(
        dir.path(),
        &[&args[..], &["--requests", "2", "--concurrency", "2"]].concat(),
    );
    assert!(!bench.status.success());
    let o = stdout(&bench);
    assert!(o.contains("2 failed") && o.contains("api-key=***"), "{o}");
    assert_no_key(&bench, dir.path(), &[USERINFO_KEY, QUERY_KEY]);
}

/// Every broken file given after `args`: the error names the file and what is wrong, never
/// the key in it.
fn config_errors_are_masked(args: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    // Each broken file, and what its error must still say.
    let cases = [
        // An unknown field: the parse error quotes the line.
        (
            format!("[llm.models.m]\nmodel = \"x\"\napi_key = \"{TOML_KEY}\"\n"),
            "unknown field `api_key`",
        ),
        // A broken line: the snippet shows it.
        (
            format!("[llm.models.m]\nmodel = \"x\"\napi_key = \"{TOML_KEY}\n"),
            "line 3",
        ),
        // A wrong type: the message quotes the value.
        (
            format!("[llm.models.m]\nmodel = \"x\"\nrpm = \"{TOML_KEY}\"\n"),
            "expected u32",
        ),
        // A bad base_url holding a key.
        (
            format!("[llm.models.m]\nmodel = \"x\"\nbase_url = \"ftp://user:{TOML_KEY}@host/v1\"\n"),
            "llm.models.m.base_url",
        ),
        (
            format!("[llm.models.m]\nmodel = \"x\"\nbase_url = \"ftp://host/v1?key={TOML_KEY}\"\n"),
            "llm.models.m.base_url",
        ),
    ];
    for (text, says) in &cases {
        std::fs::write(&p, text).unwrap();
        let mut all = args.to_vec();
        all.push(p.to_str().unwrap());
        let out = flexvln_in(dir.path(), &all);
        let e = stderr(&out);
        assert!(!out.status.success(), "{text}: accepted");
        assert!(
            e.contains("exp.toml") && e.contains("***") && e.contains(says),
            "{text}: {e}"
        );
        assert!(
            !e.contains(TOML_KEY) && !e.contains("PLANTED"),
            "{text}: the key is echoed:\n{e}"
        );
        assert!(!stdout(&out).contains(TOML_KEY));
    }
}

#[test]
fn config_errors_never_echo_a_key() {
    config_errors_are_masked(&["llm", "bench", "--requests", "1", "--concurrency", "1", "--config"]);
}

#[test]
#[ignore = "needs the shared data: run scripts/test.sh"]
fn config_errors_of_eval_never_echo_a_key() {
    let data = shared_data();
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    config_errors_are_masked(&[
        "--data-dir",
        data.to_str().unwrap(),
        "eval",
        "--out",
        run.to_str().unwrap(),
        "--config",
    ]);
}

#[test]
fn the_binary_knows_the_revision_it_was_built_from() {
    // What the build saw (build.rs), against what git says of the source tree now.
    let built = flexvln::GIT_REVISION;
    let head = Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    match head {
        Some(h) => assert_eq!(built.trim_end_matches("-dirty"), h, "built from {built}, HEAD is {h}"),
        None => assert_eq!(built, "unknown"),
    }
    // Asked from outside any checkout, with git unable to find one.
    let dir = tempfile::tempdir().unwrap();
    let v = flexvln_in(dir.path(), &["--version"]);
    assert!(stdout(&v).contains(&format!("({built})")), "{}", stdout(&v));
}

#[test]
#[ignore = "needs the shared data: run scripts/test.sh"]
fn the_manifest_records_the_revision_the_binary_was_built_from() {
    let server = scripted_mock();
    let dir = tempfile::tempdir().unwrap();
    let exp = write_exp(dir.path(), &server.base_url());
    let run = dir.path().join("run");
    // Run from a directory outside any checkout, with git unable to find one.
    let out = eval_in(dir.path(), &exp, &run, &["--limit", "1"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(manifest(&run)["git_revision"].as_str(), Some(flexvln::GIT_REVISION));
}

#[test]
fn control_bytes_in_a_model_key_print_escaped() {
    let dir = tempfile::tempdir().unwrap();
    let exp = dir.path().join("bench.toml");
    std::fs::write(&exp, "[llm.models.m]\nmodel = \"mock-model\"\n").unwrap();
    let key = "m\x1b[2J\rX";
    let args = ["llm", "bench", "--config", exp.to_str().unwrap(), "--model", key];
    let out = flexvln_in(
        dir.path(),
        &[&args[..], &["--requests", "1", "--concurrency", "1"]].concat(),
    );
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(
        e.contains("m\\x1b[2J\\rX") && !e.contains('\x1b') && !e.contains('\r'),
        "{e:?}"
    );
}

#[test]
#[ignore = "needs the shared data: run scripts/test.sh"]
fn an_episode_id_with_control_bytes_prints_escaped() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let exp = write_exp(dir.path(), &server.base_url());
    let run = dir.path().join("run");
    let id = "ep\x1b[2J\x1b]0;pwned\x07\rX\u{202e}";
    let out = eval_in(dir.path(), &exp, &run, &["--episodes", id]);
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(e.contains("ep\\x1b[2J\\x1b]0;pwned\\x07\\rX\\u{202e}"), "{e:?}");
    assert!(
        !e.contains('\x1b') && !e.contains('\x07') && !e.contains('\r') && !e.contains('\u{202e}'),
        "raw control characters on stderr: {e:?}"
    );
}

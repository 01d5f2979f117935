//! `flexvln data fetch` / `data check` against a loopback HTTP mirror of the shared data.
//!
//! The mirror serves `/{repo}/{commit}/{path}` for every manifest entry from the shared
//! data root (`FLEXVLN_TEST_SHARED`, else `../shared/data`), synthesises the upstream
//! per-viewpoint REVERIE box files from `BBoxes.json`, honours `Range: bytes=N-`, and can
//! corrupt a file, drop the connection half-way through a body, answer 503, or serve
//! replacement bytes. It logs every request.

use std::collections::{HashMap, HashSet};
use std::io::{BufRead, BufReader, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use flexvln::data::{bbox_upstream_path, check, fetch, EntryKind, FetchOptions, FileStatus, Group, Manifest};
use flexvln::datadir::DataRoot;

/// The reference copy the mirror serves: fails saying where to put it when absent.
fn shared_root() -> PathBuf {
    let p = std::env::var_os("FLEXVLN_TEST_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join("shared")
                .join("data")
        });
    assert!(
        p.join("cvdn").join("NDH_val_seen.json").is_file(),
        "data_fetch: shared data not found at {} (set FLEXVLN_TEST_SHARED to a data root)",
        p.display()
    );
    p
}

macro_rules! shared_or_skip {
    () => {
        shared_root()
    };
}

// ---------------------------------------------------------------------------
// Loopback mirror

#[derive(Clone)]
enum Source {
    File(PathBuf),
    Bytes(Arc<Vec<u8>>),
}

#[derive(Debug, Clone)]
struct Req {
    path: String,
    range: Option<String>,
}

#[derive(Default)]
struct Faults {
    corrupt: HashSet<String>,
    drop_first: HashMap<String, usize>,
    fail_first: HashMap<String, usize>,
    replace: HashMap<String, Vec<u8>>,
    not_found: HashSet<String>,
}

struct State {
    routes: HashMap<String, Source>,
    faults: Mutex<Faults>,
    log: Mutex<Vec<Req>>,
}

struct Mirror {
    base: String,
    state: Arc<State>,
}

fn manifest() -> &'static Manifest {
    Manifest::builtin().expect("built-in manifest")
}

/// URL path of a manifest file (`/{repo}/{commit}/{upstream}`).
fn url_path(local: &str) -> String {
    let e = manifest()
        .get(local)
        .unwrap_or_else(|| panic!("{local} not in manifest"));
    format!(
        "/{}/{}/{}",
        e.repo.as_ref().unwrap(),
        e.commit.as_ref().unwrap(),
        e.upstream.as_ref().unwrap()
    )
}

fn bbox_url_path(scan: &str, vp: &str) -> String {
    let e = manifest().get("reverie/BBoxes.json").unwrap();
    format!(
        "/{}/{}/{}",
        e.repo.as_ref().unwrap(),
        e.commit.as_ref().unwrap(),
        bbox_upstream_path(e.upstream.as_ref().unwrap(), scan, vp)
    )
}

impl Mirror {
    fn start(shared: &Path, with_bboxes: bool) -> Mirror {
        let mut routes = HashMap::new();
        for e in manifest().entries() {
            if e.kind == EntryKind::File {
                routes.insert(url_path(&e.path), Source::File(e.local_path(shared)));
            }
        }
        if with_bboxes {
            let text = std::fs::read_to_string(shared.join("reverie/BBoxes.json")).unwrap();
            let merged: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&text).unwrap();
            for (key, inner) in merged {
                let (scan, vp) = key.split_once('_').unwrap();
                let mut one = serde_json::Map::new();
                one.insert(vp.to_string(), inner);
                // upstream files are pretty-printed with indent 2
                let body = serde_json::to_string_pretty(&serde_json::Value::Object(one)).unwrap();
                routes.insert(bbox_url_path(scan, vp), Source::Bytes(Arc::new(body.into_bytes())));
            }
        }
        let state = Arc::new(State {
            routes,
            faults: Mutex::new(Faults::default()),
            log: Mutex::new(Vec::new()),
        });
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let base = format!("http://{}", listener.local_addr().unwrap());
        let st = state.clone();
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                let Ok(conn) = conn else { continue };
                let st = st.clone();
                std::thread::spawn(move || {
                    let _ = serve_conn(conn, &st);
                });
            }
        });
        Mirror { base, state }
    }

    fn faults(&self) -> std::sync::MutexGuard<'_, Faults> {
        self.state.faults.lock().unwrap()
    }

    fn requests(&self) -> Vec<Req> {
        self.state.log.lock().unwrap().clone()
    }

    fn requests_for(&self, path: &str) -> Vec<Req> {
        self.requests().into_iter().filter(|r| r.path == path).collect()
    }

    fn clear_log(&self) {
        self.state.log.lock().unwrap().clear();
    }

    fn options(&self, dest: &Path, only: &[Group]) -> FetchOptions {
        let mut o = FetchOptions::new(dest);
        o.only = Some(only.to_vec());
        o.base_url = self.base.clone();
        o.quiet = true;
        o.retries = 3;
        o.retry_backoff = Duration::from_millis(5);
        o.timeout = Duration::from_secs(20);
        o
    }
}

fn serve_conn(stream: TcpStream, st: &State) -> std::io::Result<()> {
    stream.set_nodelay(true)?; // no Nagle / delayed-ACK stalls between header and body writes
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut out = stream;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line)? == 0 {
            return Ok(());
        }
        let mut parts = line.split_whitespace();
        let _method = parts.next();
        let path = parts.next().unwrap_or("").to_string();
        let mut range = None;
        loop {
            let mut h = String::new();
            if reader.read_line(&mut h)? == 0 {
                return Ok(());
            }
            let h = h.trim_end();
            if h.is_empty() {
                break;
            }
            if let Some((k, v)) = h.split_once(':') {
                if k.trim().eq_ignore_ascii_case("range") {
                    range = Some(v.trim().to_string());
                }
            }
        }
        st.log.lock().unwrap().push(Req {
            path: path.clone(),
            range: range.clone(),
        });

        let (drop_now, fail_now, corrupt, replacement) = {
            let mut f = st.faults.lock().unwrap();
            let drop_now = match f.drop_first.get_mut(&path) {
                Some(n) if *n > 0 => {
                    *n -= 1;
                    true
                }
                _ => false,
            };
            let fail_now = match f.fail_first.get_mut(&path) {
                Some(n) if *n > 0 => {
                    *n -= 1;
                    true
                }
                _ => false,
            };
            let replacement = if f.not_found.contains(&path) {
                None
            } else {
                f.replace.get(&path).cloned()
            };
            (drop_now, fail_now, f.corrupt.contains(&path), replacement)
        };
        let gone = st.faults.lock().unwrap().not_found.contains(&path);
        if fail_now {
            out.write_all(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\n\r\n")?;
            continue;
        }
        let data: Option<Vec<u8>> = match replacement {
            Some(r) => Some(r),
            None if gone => None,
            None => match st.routes.get(&path) {
                Some(Source::File(p)) => std::fs::read(p).ok(),
                Some(Source::Bytes(b)) => Some(b.as_ref().clone()),
                None => None,
            },
        };
        let Some(mut data) = data else {
            out.write_all(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n")?;
            continue;
        };
        if corrupt {
            let mid = data.len() / 2;
            data[mid] ^= 0x20;
        }
        let len = data.len();
        let start = range
            .as_deref()
            .and_then(|r| r.strip_prefix("bytes="))
            .and_then(|r| r.strip_suffix('-'))
            .and_then(|n| n.parse::<usize>().ok());
        let (head, body) = match start {
            Some(s) if s >= len => {
                let h = format!(
                    "HTTP/1.1 416 Range Not Satisfiable\r\nContent-Range: bytes */{len}\r\nContent-Length: 0\r\n\r\n"
                );
                (h, &data[0..0])
            }
            Some(s) => {
                let h = format!(
                    "HTTP/1.1 206 Partial Content\r\nContent-Range: bytes {s}-{}/{len}\r\nContent-Length: {}\r\n\r\n",
                    len - 1,
                    len - s
                );
                (h, &data[s..])
            }
            None => (format!("HTTP/1.1 200 OK\r\nContent-Length: {len}\r\n\r\n"), &data[..]),
        };
        out.write_all(head.as_bytes())?;
        if drop_now {
            out.write_all(&body[..body.len() / 2])?;
            out.flush()?;
            let _ = out.shutdown(Shutdown::Both);
            return Ok(());
        }
        out.write_all(body)?;
        out.flush()?;
    }
}

// ---------------------------------------------------------------------------
// helpers

fn assert_same_as_shared(shared: &Path, dest: &Path, rel: &str) {
    let want = std::fs::read(shared.join(rel)).unwrap();
    let got = std::fs::read(dest.join(rel)).unwrap_or_else(|e| panic!("{rel} not fetched: {e}"));
    assert!(got == want, "{rel} differs from the shared copy");
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

fn no_part_files(dir: &Path) {
    let parts: Vec<_> = files_under(dir)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(".part"))
        .collect();
    assert!(parts.is_empty(), "left-over partial files: {parts:?}");
}

fn fetchable_paths(groups: &[Group]) -> Vec<String> {
    manifest()
        .select(Some(groups))
        .filter(|e| e.kind == EntryKind::File)
        .map(|e| e.path.clone())
        .collect()
}

// ---------------------------------------------------------------------------
// tests

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn fetch_small_groups_then_refetch_is_a_no_op() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let groups = [Group::Cvdn, Group::Mp3dMeta];
    let opts = mirror.options(tmp.path(), &groups);

    let report = fetch(&opts).unwrap();
    assert!(report.is_success(), "{report}");
    let want = fetchable_paths(&groups);
    assert_eq!(want.len(), 8, "cvdn: 3 files, mp3d_meta: 5 fetchable");
    let mut fetched = report.fetched.clone();
    fetched.sort();
    let mut want_sorted = want.clone();
    want_sorted.sort();
    assert_eq!(fetched, want_sorted);
    for rel in &want {
        assert_same_as_shared(&shared, tmp.path(), rel);
    }
    // local-only files are reported, not fetched
    assert!(report
        .notes
        .iter()
        .any(|n| n.contains("mp3d_meta/mp3d_region_label_codes.json")));
    assert!(!tmp.path().join("mp3d_meta/mp3d_region_label_codes.json").exists());
    no_part_files(tmp.path());
    assert_eq!(mirror.requests().len(), 8, "one request per file");
    assert_eq!(report.requests, 8);

    // Everything present: a second run sends no request at all.
    mirror.clear_log();
    let again = fetch(&opts).unwrap();
    assert!(again.is_success());
    assert!(again.fetched.is_empty(), "{:?}", again.fetched);
    assert_eq!(again.present.len(), 8);
    assert_eq!(mirror.requests().len(), 0, "{:?}", mirror.requests());
    assert_eq!(again.requests, 0);

    // and check agrees (local-only files are absent but not required)
    let rep = check(&DataRoot::at(tmp.path()), Some(&groups));
    assert!(rep.is_ok(), "{rep}");
    let local = rep
        .file("mp3d_meta/region_labels_mp_region_classification.json")
        .unwrap();
    assert_eq!(local.status, FileStatus::Missing);
    assert!(!local.required);
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn dropped_connection_is_resumed_with_range_and_5xx_retried() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let big = url_path("cvdn/NDH_val_unseen.json");
    let small = url_path("cvdn/scans_dialog.txt");
    mirror.faults().drop_first.insert(big.clone(), 2);
    mirror.faults().fail_first.insert(small.clone(), 2);

    let report = fetch(&mirror.options(tmp.path(), &[Group::Cvdn])).unwrap();
    assert!(report.is_success(), "{report}");
    assert_same_as_shared(&shared, tmp.path(), "cvdn/NDH_val_unseen.json");
    assert_same_as_shared(&shared, tmp.path(), "cvdn/scans_dialog.txt");
    no_part_files(tmp.path());

    let len = std::fs::metadata(shared.join("cvdn/NDH_val_unseen.json"))
        .unwrap()
        .len() as usize;
    let first_cut = len / 2;
    let second_cut = first_cut + (len - first_cut) / 2;
    let reqs: Vec<Option<String>> = mirror.requests_for(&big).into_iter().map(|r| r.range).collect();
    assert_eq!(
        reqs,
        vec![
            None,
            Some(format!("bytes={first_cut}-")),
            Some(format!("bytes={second_cut}-"))
        ],
        "resumed from the bytes already received"
    );
    assert_eq!(mirror.requests_for(&small).len(), 3, "two 503s then success");
    // bytes received: no byte of the big file was downloaded twice
    let other: u64 = ["cvdn/NDH_val_seen.json", "cvdn/scans_dialog.txt"]
        .iter()
        .map(|p| std::fs::metadata(shared.join(p)).unwrap().len())
        .sum();
    assert_eq!(report.bytes_downloaded, len as u64 + other);
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn retries_are_bounded_and_partial_download_kept_for_resume() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let p = url_path("cvdn/NDH_val_seen.json");
    mirror.faults().drop_first.insert(p.clone(), 100);
    let mut opts = mirror.options(tmp.path(), &[Group::Cvdn]);
    opts.retries = 2;
    let report = fetch(&opts).unwrap();
    assert!(!report.is_success());
    assert_eq!(report.failed.len(), 1, "{report}");
    let f = &report.failed[0];
    assert_eq!(f.path, "cvdn/NDH_val_seen.json");
    assert!(f.url.ends_with(&p), "{}", f.url);
    assert!(f.reason.contains("gave up after 3 attempts"), "{}", f.reason);
    assert_eq!(mirror.requests_for(&p).len(), 3);
    assert!(
        !tmp.path().join("cvdn/NDH_val_seen.json").exists(),
        "nothing at the final path"
    );
    let part = tmp.path().join("cvdn/NDH_val_seen.json.part");
    let kept = std::fs::metadata(&part).expect(".part kept for resume").len();
    assert!(kept > 0);

    // Next run (server healthy) resumes from the .part with a Range request.
    mirror.faults().drop_first.clear();
    mirror.clear_log();
    let report = fetch(&opts).unwrap();
    assert!(report.is_success(), "{report}");
    assert_eq!(report.fetched, vec!["cvdn/NDH_val_seen.json".to_string()]);
    let reqs = mirror.requests_for(&p);
    assert_eq!(reqs.len(), 1);
    assert_eq!(reqs[0].range.as_deref(), Some(format!("bytes={kept}-").as_str()));
    assert_same_as_shared(&shared, tmp.path(), "cvdn/NDH_val_seen.json");
    no_part_files(tmp.path());
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn corrupt_file_is_reported_and_not_placed() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let bad = url_path("r2r/R2R_val_seen.json");
    mirror.faults().corrupt.insert(bad.clone());

    let report = fetch(&mirror.options(tmp.path(), &[Group::R2r])).unwrap();
    assert!(!report.is_success());
    assert_eq!(report.failed.len(), 1, "{report}");
    let f = &report.failed[0];
    assert_eq!(f.path, "r2r/R2R_val_seen.json");
    assert_eq!(f.url, format!("{}{bad}", mirror.base));
    assert!(
        f.reason.contains("corrupt") && f.reason.contains("sha256"),
        "{}",
        f.reason
    );
    assert_eq!(mirror.requests_for(&bad).len(), 2, "retried once from scratch");
    assert!(mirror.requests_for(&bad).iter().all(|r| r.range.is_none()));
    assert!(!tmp.path().join("r2r/R2R_val_seen.json").exists());
    assert!(!tmp.path().join("r2r/R2R_val_seen.json.part").exists());
    for rel in ["r2r/R2R_train.json", "r2r/R2R_val_unseen.json", "r2r/R2R_test.json"] {
        assert_same_as_shared(&shared, tmp.path(), rel);
    }
    assert_eq!(report.fetched.len(), 3);
    let text = report.to_string();
    assert!(
        text.contains("1 failed") && text.contains("FAILED r2r/R2R_val_seen.json"),
        "{text}"
    );

    // An existing file with the wrong contents is replaced (atomically) by a good one.
    mirror.faults().corrupt.clear();
    std::fs::write(tmp.path().join("r2r/R2R_test.json"), b"[]").unwrap();
    let report = fetch(&mirror.options(tmp.path(), &[Group::R2r])).unwrap();
    assert!(report.is_success(), "{report}");
    assert_eq!(
        report.fetched,
        vec!["r2r/R2R_test.json".to_string(), "r2r/R2R_val_seen.json".to_string()]
    );
    assert_same_as_shared(&shared, tmp.path(), "r2r/R2R_test.json");
    assert_same_as_shared(&shared, tmp.path(), "r2r/R2R_val_seen.json");
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn check_reports_ok_missing_corrupt_and_soon() {
    let shared = shared_or_skip!();
    let tmp = tempfile::tempdir().unwrap();
    let root = DataRoot::at(tmp.path());
    std::fs::create_dir_all(tmp.path().join("cvdn")).unwrap();
    for rel in ["cvdn/NDH_val_seen.json", "cvdn/NDH_val_unseen.json"] {
        std::fs::copy(shared.join(rel), tmp.path().join(rel)).unwrap();
    }
    let rep = check(&root, Some(&[Group::Cvdn]));
    assert!(!rep.is_ok());
    assert_eq!(rep.file("cvdn/NDH_val_seen.json").unwrap().status, FileStatus::Ok);
    assert_eq!(rep.file("cvdn/scans_dialog.txt").unwrap().status, FileStatus::Missing);
    assert_eq!(rep.groups.len(), 1);

    // flip one byte: same size, different sum
    let p = tmp.path().join("cvdn/NDH_val_seen.json");
    let mut bytes = std::fs::read(&p).unwrap();
    bytes[1000] ^= 0x01;
    std::fs::write(&p, &bytes).unwrap();
    std::fs::copy(
        shared.join("cvdn/scans_dialog.txt"),
        tmp.path().join("cvdn/scans_dialog.txt"),
    )
    .unwrap();
    let rep = check(&root, Some(&[Group::Cvdn]));
    assert!(!rep.is_ok());
    let c = rep.file("cvdn/NDH_val_seen.json").unwrap();
    assert!(
        matches!(&c.status, FileStatus::Corrupt { reason } if reason.contains("sha256")),
        "{c:?}"
    );
    assert_eq!(rep.file("cvdn/scans_dialog.txt").unwrap().status, FileStatus::Ok);
    assert_eq!(rep.failures().count(), 1);
    let table = rep.to_string();
    assert!(
        table.contains("cvdn/NDH_val_seen.json") && table.contains("corrupt"),
        "{table}"
    );
    let j = rep.to_json();
    assert_eq!(j["ok"], false);
    assert_eq!(j["groups"][0]["group"], "cvdn");
    assert!(j["groups"][0]["files"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f["path"] == "cvdn/NDH_val_seen.json" && f["status"] == "corrupt"));

    // restore: ok
    std::fs::copy(shared.join("cvdn/NDH_val_seen.json"), &p).unwrap();
    assert!(check(&root, Some(&[Group::Cvdn])).is_ok());

    // SOON: absent is not a failure; a placed file is validated.
    assert!(check(&root, Some(&[Group::Soon])).is_ok());
    std::fs::create_dir_all(root.soon_dir()).unwrap();
    let c = serde_json::json!({"heading": 0.5, "elevation": 0.1});
    let item = serde_json::json!({"scan": "s", "path": ["a", "b"], "instructions": ["find the chair"], "bboxes": [{"image_id": "b",
        "target": {"center": c, "left_top": c, "right_top": c, "right_bottom": c, "left_bottom": c}}]});
    std::fs::write(
        root.soon_dir().join("val_unseen_house.jsonl"),
        format!("{item}\n{item}\n"),
    )
    .unwrap();
    let rep = check(&root, Some(&[Group::Soon]));
    assert!(rep.is_ok(), "{rep}");
    assert_eq!(rep.file("soon/val_unseen_house.jsonl").unwrap().status, FileStatus::Ok);
    let mut broken = item.clone();
    broken["path"] = serde_json::json!("a");
    std::fs::write(
        root.soon_dir().join("test.json"),
        serde_json::to_string(&vec![item, broken]).unwrap(),
    )
    .unwrap();
    let rep = check(&root, Some(&[Group::Soon]));
    assert!(!rep.is_ok());
    let f = rep.file("soon/test.json").unwrap();
    assert!(
        matches!(&f.status, FileStatus::Invalid { reason } if reason.contains("test.json") && reason.contains("record 1") && reason.contains("`path`")),
        "{f:?}"
    );
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn reverie_bbox_merge_reproduces_bboxes_json() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, true);
    let tmp = tempfile::tempdir().unwrap();
    let opts = {
        let mut o = mirror.options(tmp.path(), &[Group::Reverie]);
        o.concurrency = 16;
        o
    };
    // One per-viewpoint file is wrong upstream (wrong key): the merge fails, naming it.
    let merged: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(shared.join("reverie/BBoxes.json")).unwrap()).unwrap();
    let total = merged.len();
    assert_eq!(total, 10_567);
    let key = merged.keys().nth(1234).unwrap().clone();
    drop(merged);
    let (scan, vp) = key.split_once('_').unwrap();
    let bad = bbox_url_path(scan, vp);
    mirror
        .faults()
        .replace
        .insert(bad.clone(), br#"{"someOtherViewpoint": {}}"#.to_vec());

    let report = fetch(&opts).unwrap();
    assert!(!report.is_success());
    assert!(
        report.notes.iter().any(|n| n.contains("connectivity")),
        "{:?}",
        report.notes
    );
    let vp_fail = report
        .failed
        .iter()
        .find(|f| f.url.ends_with(&bad))
        .unwrap_or_else(|| panic!("{report}"));
    assert!(vp_fail.path.contains(&format!("{key}.json")), "{vp_fail:?}");
    assert!(vp_fail.reason.contains(vp), "{vp_fail:?}");
    assert_eq!(
        report.failed.len(),
        2,
        "the merged file and the one per-viewpoint file: {report}"
    );
    assert!(!tmp.path().join("reverie/BBoxes.json").exists());
    // connectivity and the other REVERIE files are in place
    for rel in fetchable_paths(&[Group::Connectivity, Group::Reverie]) {
        assert_same_as_shared(&shared, tmp.path(), &rel);
    }
    let bbox_requests = mirror.requests().iter().filter(|r| r.path.contains("/BBox/")).count();
    assert_eq!(bbox_requests, total);

    // Fixed upstream: the next run downloads only the missing per-viewpoint file.
    mirror.faults().replace.clear();
    mirror.clear_log();
    let report = fetch(&opts).unwrap();
    assert!(report.is_success(), "{report}");
    assert_eq!(report.fetched, vec!["reverie/BBoxes.json".to_string()]);
    let reqs = mirror.requests();
    assert_eq!(reqs.len(), 1, "only the missing per-viewpoint file: {reqs:?}");
    assert_eq!(reqs[0].path, bad);
    assert_same_as_shared(&shared, tmp.path(), "reverie/BBoxes.json");
    assert!(
        !tmp.path().join("reverie/BBox.part").exists(),
        "per-viewpoint cache removed"
    );
    no_part_files(tmp.path());
    let rep = check(&DataRoot::at(tmp.path()), Some(&[Group::Connectivity, Group::Reverie]));
    assert!(rep.is_ok(), "{rep}");
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn binary_fetch_and_check_end_to_end() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let bad = url_path("mp3d_meta/mpcat40.tsv");
    mirror.faults().corrupt.insert(bad);
    let bin = env!("CARGO_BIN_EXE_flexvln");
    let run = |args: &[&str]| {
        let out = std::process::Command::new(bin)
            .arg("--data-dir")
            .arg(tmp.path())
            .args(args)
            .env_remove("FLEXVLN_DATA_BASE_URL")
            .env_remove("FLEXVLN_DATA")
            .output()
            .unwrap();
        (
            out.status,
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (status, stdout, stderr) = run(&[
        "data",
        "fetch",
        "--only",
        "mp3d_meta,cvdn",
        "--base-url",
        &mirror.base,
        "--quiet",
    ]);
    assert!(!status.success(), "corrupt file must fail the run\n{stdout}\n{stderr}");
    assert!(
        stdout.contains("FAILED mp3d_meta/mpcat40.tsv") && stdout.contains("corrupt"),
        "{stdout}"
    );
    assert!(stdout.contains("7 fetched") && stdout.contains("1 failed"), "{stdout}");
    assert!(!tmp.path().join("mp3d_meta/mpcat40.tsv").exists());

    let (status, stdout, _) = run(&["data", "check", "--only", "mp3d_meta,cvdn", "--json"]);
    assert!(!status.success());
    let j: serde_json::Value = serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(j["ok"], false);
    let files: Vec<&serde_json::Value> = j["groups"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|g| g["files"].as_array().unwrap())
        .collect();
    let st = |p: &str| {
        files
            .iter()
            .find(|f| f["path"] == p)
            .map(|f| f["status"].clone())
            .unwrap()
    };
    assert_eq!(st("mp3d_meta/mpcat40.tsv"), "missing");
    assert_eq!(st("cvdn/NDH_val_seen.json"), "ok");

    // FLEXVLN_DATA_BASE_URL is honoured; the healthy mirror completes the set.
    mirror.faults().corrupt.clear();
    let out = std::process::Command::new(bin)
        .arg("--data-dir")
        .arg(tmp.path())
        .args(["data", "fetch", "--only", "mp3d_meta,cvdn", "-q"])
        .env("FLEXVLN_DATA_BASE_URL", &mirror.base)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("1 fetched, 7 already present, 0 failed"), "{stdout}");
    let (status, stdout, _) = run(&["data", "check", "--only", "mp3d_meta,cvdn"]);
    assert!(status.success(), "{stdout}");
    assert!(stdout.contains("all required files present"), "{stdout}");
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn missing_upstream_file_fails_cleanly_and_merge_needs_connectivity() {
    let shared = shared_or_skip!();
    let mirror = Mirror::start(&shared, false);
    let tmp = tempfile::tempdir().unwrap();
    let gone = url_path("connectivity/17DRP5sb8fy_connectivity.json");
    mirror.faults().not_found.insert(gone.clone());
    let report = fetch(&mirror.options(tmp.path(), &[Group::Reverie])).unwrap();
    assert!(!report.is_success());
    let paths: Vec<&str> = report.failed.iter().map(|f| f.path.as_str()).collect();
    assert_eq!(
        paths,
        vec!["connectivity/17DRP5sb8fy_connectivity.json", "reverie/BBoxes.json"],
        "{report}"
    );
    assert!(report.failed[0].reason.contains("404"), "{report}");
    assert_eq!(mirror.requests_for(&gone).len(), 1, "a 404 is not retried");
    let merge = &report.failed[1].reason;
    assert!(
        merge.contains("17DRP5sb8fy_connectivity.json") && merge.contains("--only connectivity"),
        "{merge}"
    );
    assert!(
        !mirror.requests().iter().any(|r| r.path.contains("/BBox/")),
        "no box file requested"
    );
    assert!(!tmp
        .path()
        .join("connectivity/17DRP5sb8fy_connectivity.json.part")
        .exists());
    assert!(!tmp.path().join("reverie/BBoxes.json").exists());
    assert_same_as_shared(&shared, tmp.path(), "reverie/data_v2/REVERIE_val_unseen.json");
}

#[test]
fn soon_is_not_downloaded_but_explained() {
    let tmp = tempfile::tempdir().unwrap();
    let mut o = FetchOptions::new(tmp.path());
    o.only = Some(vec![Group::Soon]);
    o.base_url = "http://127.0.0.1:9".into(); // nothing listens; nothing may be requested
    o.quiet = true;
    let report = fetch(&o).unwrap();
    assert!(report.is_success(), "{report}");
    assert_eq!(report.requests, 0);
    let text = report.to_string();
    for needle in [
        "https://github.com/ZhuFengdaaa/SOON",
        "val_unseen_house.json",
        "bert_enc",
        ".jsonl",
        "soon",
    ] {
        assert!(text.contains(needle), "{needle} missing from: {text}");
    }
    let mut bad = FetchOptions::new(tmp.path());
    bad.base_url = "ftp://example.org".into();
    assert!(fetch(&bad).is_err());
}

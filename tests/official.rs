//! Cross-check against an independent reference scorer (`tests/reference/official_metrics.py`,
//! networkx + the official formulas) on the full validation-unseen splits.

use std::process::Command;

use crate::support::{flexvln, python, shared_data, stderr, stdout};

#[ignore = "needs the shared data, python3 with networkx and numpy: run scripts/test.sh"]
#[test]
fn flexvln_score_agrees_with_the_reference_scorer() {
    let data = shared_data();
    let py = python(&["networkx", "numpy"]);
    let dir = tempfile::tempdir().unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/reference/official_metrics.py");
    for dataset in ["reverie", "r2r", "cvdn"] {
        let sub = dir.path().join(format!("{dataset}.json"));
        let d = data.to_str().unwrap();
        let o = flexvln(&[
            "--data-dir",
            d,
            "baseline",
            "--agent",
            "random",
            "--dataset",
            dataset,
            "--split",
            "val_unseen",
            "--seed",
            "11",
            "--out",
            sub.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let ours = flexvln(&[
            "--data-dir",
            d,
            "score",
            "--dataset",
            dataset,
            "--split",
            "val_unseen",
            "--json",
            sub.to_str().unwrap(),
        ]);
        assert!(ours.status.success(), "{}", stderr(&ours));
        let ours: serde_json::Value = serde_json::from_str(&stdout(&ours)).unwrap();
        let reference = Command::new(&py)
            .args([script, dataset, "val_unseen", d, sub.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(
            reference.status.success(),
            "{}",
            String::from_utf8_lossy(&reference.stderr)
        );
        let reference: serde_json::Value = serde_json::from_slice(&reference.stdout).unwrap();
        let reference = reference.as_object().unwrap();
        assert!(reference.len() >= 3);
        for (k, want) in reference {
            let got = ours[k.as_str()]
                .as_f64()
                .unwrap_or_else(|| panic!("{dataset}: flexvln lacks `{k}`: {ours}"));
            let want = want.as_f64().unwrap();
            assert!(
                (got - want).abs() < 1e-9,
                "{dataset} {k}: flexvln {got} vs reference {want}"
            );
        }
    }
}

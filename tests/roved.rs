//! ROVED end to end over real Zenoh and real Meta-World, at tiny settings:
//! a labeller embeds the task sentence and every frame; after the first
//! (oracle-only) round each round's pairs are labelled by the VLE, the
//! router trusts, flips or sends them to the oracle (at most a quarter of
//! a round), and the decision log agrees with the labels the learner
//! trained on. `roved-adapt-refit` trains fresh adapters on the run's last
//! checkpoint. A second run starts its adapters from the first's.

use roved_tests::*;
use std::collections::BTreeMap;

const PAIRS: usize = 24;

fn roved_sets(run: &Run, extra: &[String]) -> Vec<String> {
    let weights = workspace_root().join("services/vle/weights/roved-vle.safetensors");
    let mut sets = vec![
        "run.method=\"roved\"".to_string(),
        "vle.replicas=1".into(),
        format!("vle.weights={:?}", weights.display().to_string()),
        "vle.frames_per_job=20".into(),
        "vle.drain_timeout_s=240.0".into(),
        format!("feedback.pairs_per_round={PAIRS}"),
        "feedback.sampling=\"uniform\"".into(),
        "adapt.steps_per_round=20".into(),
        "adapt.pair_batch=8".into(),
        "adapt.invdyn_batch=64".into(),
        // A run this small, whose reward model is never very sure, has
        // pairs of every kind with a low flip threshold (P_theta < 0.37 for
        // the VLE's label), no uncertainty term and rho the last round's
        // max trusted loss: the first VLE round trusts or flips (rho = 0),
        // later ones leave an uncertain band below tau_upper.
        "filter.tau_upper=1.0".into(),
        "filter.beta_min=0.0".into(),
        "filter.beta_max=0.0".into(),
        "filter.momentum=1.0".into(),
        // One filtering a round, before the update, so that the buffer at
        // the end holds exactly the labels the router logged (re-filtering
        // during the update is the learner's own, tested there).
        "filter.refilter_every=0".into(),
    ];
    sets.extend(extra.iter().cloned());
    let _ = run;
    sets
}

fn args(sets: &[String]) -> Vec<&str> {
    sets.iter().flat_map(|s| ["--set", s.as_str()]).collect()
}

/// The decision log's records, by round.
fn rounds(rd: &std::path::Path) -> BTreeMap<u64, Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(rd.join("decisions.jsonl")).unwrap();
    let mut by: BTreeMap<u64, Vec<serde_json::Value>> = BTreeMap::new();
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        by.entry(v["request_id"].as_u64().unwrap()).or_default().push(v);
    }
    by
}

#[test]
fn roved_end_to_end_trusts_flips_and_asks_the_oracle_within_a_quarter_of_each_round() {
    let name = "roved";
    // labeller-0, oracle, router, learner, actor, launcher.
    let run = Run::new(name, 6);
    let sets = roved_sets(&run, &[]);
    let out = finish(&run, train(&run, name, &args(&sets)));
    let rd = run.dir.0.join("runs").join(name);
    let s = summary(&run, name);
    let f = |svc: &str, k: &str| fig(&s, svc, k);
    assert_eq!(f("learner", "env_steps"), 3000.0, "{out}");

    // Rounds at 500 (20 oracle pairs), 1100, 1700, 2300, 2900 (24 VLE-labelled pairs each).
    let log = rounds(&rd);
    let sizes: Vec<usize> = log.values().map(|r| r.len()).collect();
    assert_eq!(sizes, vec![20, PAIRS, PAIRS, PAIRS, PAIRS], "one line per pair per round");
    let mut kinds: BTreeMap<String, u64> = BTreeMap::new();
    let mut oracle_answered = 0u64;
    for (i, recs) in log.values().enumerate() {
        let oracle = recs.iter().filter(|r| r["decision"] == "oracle").count();
        if i == 0 {
            assert_eq!(oracle, 20, "the first round is the oracle's");
            assert!(recs.iter().all(|r| r["round"].is_null() && r["vle_label"].is_null()));
        } else {
            assert!(oracle <= PAIRS / 4, "round {i}: {oracle} oracle pairs of {PAIRS}");
            for r in recs {
                let (loss, lo, hi) = (r["loss"].as_f64().unwrap(), r["tau_lower"].as_f64().unwrap(), r["tau_upper"].as_f64().unwrap());
                let d = r["decision"].as_str().unwrap();
                match d {
                    "vle" => assert!(loss < lo && loss <= hi, "{r}"),
                    "vle-flipped" => assert!(loss > hi, "{r}"),
                    _ => assert!(loss >= lo && loss <= hi, "{r}"),
                }
                // Diagnostics from the scripted gateway: the true returns.
                assert!(r["truth_returns"].is_array(), "{r}");
                *kinds.entry(d.to_string()).or_default() += 1;
            }
        }
        oracle_answered += recs.iter().filter(|r| r["decision"] == "oracle" && r["oracle_outcome"] == "answered").count() as u64;
    }
    for k in ["vle", "vle-flipped", "oracle"] {
        assert!(kinds.get(k).copied().unwrap_or(0) > 0, "no {k} pairs after the first round: {kinds:?}; see {}", rd.display());
    }
    // The budget holds exactly: the ledger, the gateway and the learner agree with the log.
    let ledger = std::fs::read_to_string(rd.join("oracle-ledger.jsonl")).unwrap().lines().count() as u64;
    assert_eq!(f("oracle", "oracle_used"), ledger as f64);
    assert_eq!(f("learner", "oracle_used"), ledger as f64);
    assert!(ledger <= 50 && ledger >= oracle_answered, "{ledger} {oracle_answered}");
    assert_eq!(f("learner", "vle_trusted") + f("learner", "vle_flipped"), (kinds["vle"] + kinds["vle-flipped"]) as f64);
    assert_eq!(f("learner", "vle_labels_rejected"), 0.0);

    // The last round's pairs are the last entries of the preference
    // buffer, trained with exactly the logged labels.
    let bytes = std::fs::read(rd.join("checkpoints/latest/buffers.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mass: Vec<f32> = roved_proto::le::decode(st.tensor("pref_right_mass").unwrap().data());
    let active = st.tensor("pref_active").unwrap().data().to_vec();
    let last = log.values().last().unwrap();
    let base = mass.len() - last.len();
    for (k, r) in last.iter().enumerate() {
        let (m, on) = (mass[base + k], active[base + k] == 1);
        match (r["decision"].as_str().unwrap(), r["label"].as_f64()) {
            ("uncertain", _) | ("oracle", None) => assert!(!on, "{r}: left out of training"),
            (_, Some(label)) => assert!(on && m as f64 == label, "{r}: trained with {m}"),
            (d, None) => panic!("{d} without a label: {r}"),
        }
    }
    // metrics.csv has ROVED's columns.
    let csv = std::fs::read_to_string(rd.join("metrics.csv")).unwrap();
    assert!(csv.lines().next().unwrap().ends_with("vle_label_accuracy"), "{csv}");
    assert!(rd.join("checkpoints/final/adapters.safetensors").exists());

    // A refit: fresh adapters with another temperature, trained on this
    // run's last checkpoint and written where `roved-vle report --run`
    // reads adapters; only `[adapt]` fields may change.
    let refit = |extra: &[&str]| {
        std::process::Command::new(bin_dir().join("roved-adapt-refit"))
            .current_dir(&run.dir.0)
            .args(["--run", "runs/roved", "--out", "refit"])
            .args(extra)
            .output()
            .expect("start roved-adapt-refit")
    };
    let o = refit(&["--set", "adapt.temperature=10", "--rounds", "2"]);
    let said = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success() && said.contains("at 3000 env steps") && said.contains("2 rounds of 20 steps"), "{said}");
    assert!(run.dir.0.join("refit/checkpoints/final/adapters.safetensors").exists());
    let o = refit(&["--set", "sac.batch_size=8"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("only adapt.* fields"), "{o:?}");

    // Transfer: a second run starts from this run's adapters.
    let name2 = "roved-transfer";
    let run2 = Run::new(name2, 6);
    let from = format!("adapt.init_from={:?}", rd.display().to_string());
    let sets2 = roved_sets(&run2, &[from, "run.total_env_steps=1200".into()]);
    finish(&run2, train(&run2, name2, &args(&sets2)));
    let log2 = std::fs::read_to_string(run2.dir.0.join("runs").join(name2).join("logs/learner.log")).unwrap();
    assert!(log2.contains("adapters start from another run's"), "{log2}");
}

//! End to end: every service as its own process over real Zenoh on
//! loopback, training PEBBLE on real Meta-World with tiny settings.

use roved_tests::*;
use std::process::Command;
use std::time::Duration;
use zenoh::Wait;

/// Garbage on every input topic and queryable of every service.
/// A Zenoh session connected to every service of the run.
fn garbage_session(run: &Run) -> zenoh::Session {
    let z = roved_runtime::config::ZenohSection { connect: (0..4).map(|i| format!("tcp/127.0.0.1:{}", run.base + i)).collect(), ..Default::default() };
    let session = zenoh::open(roved_runtime::args::zenoh_config(&z).unwrap()).wait().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    session
}

fn send_garbage(session: &zenoh::Session, name: &str) -> Vec<String> {
    let keys = roved_proto::Keys::new(name).unwrap();
    let garbage: &[&[u8]] = &[b"", b"\xff\xfe garbage", &[0x92, 0x63, 0x01], &roved_proto::encode(&42u8)];
    for g in garbage {
        for key in [keys.transitions(), keys.control(), keys.policy_weights()] {
            session.put(key, g.to_vec()).wait().unwrap();
        }
    }
    let mut errors = Vec::new();
    for key in [keys.router_label(), keys.oracle_query()] {
        let replies = session.get(key).payload(b"\x00garbage".to_vec()).timeout(Duration::from_secs(2)).wait().unwrap();
        while let Ok(r) = replies.recv() {
            if let Err(e) = r.result() {
                errors.push(roved_proto::decode::<roved_proto::ErrorReply>(&e.payload().to_bytes()).unwrap().message);
            }
        }
    }
    errors
}

/// Well-formed messages with hostile contents, on the topics they would
/// steer: each receiver's (service index, topic, reason) it must count.
fn send_hostile(session: &zenoh::Session, name: &str) -> Vec<(u16, &'static str, &'static str)> {
    use roved_proto::{encode, Floats, FrameEmbeddings, ModelKind, OracleRequest, SegmentPair, SegmentRef, Transition, TransitionBatch, WeightSnapshot};
    let keys = roved_proto::Keys::new(name).unwrap();
    let far = TransitionBatch {
        actor: 0,
        transitions: vec![Transition {
            seq: u64::MAX,
            obs: Floats(vec![0.0; 39]),
            next_obs: Floats(vec![0.0; 39]),
            action: Floats(vec![0.0; 4]),
            ..Default::default()
        }],
        learner_epoch: 0,
    };
    let stranger = TransitionBatch { actor: 7, ..far.clone() };
    session.put(keys.transitions(), encode(&far)).wait().unwrap();
    session.put(keys.transitions(), encode(&stranger)).wait().unwrap();
    let huge = FrameEmbeddings {
        job_id: 0,
        actor: 0,
        seqs: vec![0],
        dim: 100_000,
        data: Floats(vec![0.0; 100_000]),
        replica: "x".into(),
        backbone: "x".into(),
        learner_epoch: 0,
    };
    session.put(keys.embeddings(), encode(&huge)).wait().unwrap();
    let snapshot = WeightSnapshot { kind: ModelKind::Policy, version: u64::MAX, env_steps: 0, tensors: vec![] };
    session.put(keys.policy_weights(), encode(&snapshot)).wait().unwrap();
    // A run control letting the actor run past the run's length.
    let control = roved_proto::RunControl { allowed_env_steps: u64::MAX, start_seq: 0, start_episode: 0, stop: false, learner_epoch: 1 };
    session.put(keys.control(), encode(&control)).wait().unwrap();
    // A pair of one-step segments, twice: never asked, never charged.
    let short = SegmentPair { pair_id: 9_999, left: SegmentRef { actor: 0, start_seq: 0, len: 1 }, right: SegmentRef { actor: 0, start_seq: 5, len: 1 } };
    let req = OracleRequest { request_id: 9_999, pairs: vec![short, short] };
    let replies = session.get(keys.oracle_query()).payload(encode(&req)).timeout(Duration::from_secs(2)).wait().unwrap();
    while replies.recv().is_ok() {}
    vec![
        (0, "transitions", "seq_beyond_horizon"),
        (0, "transitions", "unknown_actor"),
        (0, "oracle/query", "segment_length"),
        (2, "transitions", "seq_beyond_horizon"),
        (2, "transitions", "unknown_actor"),
        (2, "embeddings", "wrong_size"),
        (3, "weights/policy", "version_beyond_horizon"),
        (3, "control", "beyond_horizon"),
    ]
}

#[test]
fn hostile_contents_are_counted_and_dropped_and_the_run_finishes_within_its_budget() {
    let name = "hostile";
    let (run, child) = start(name);
    let metrics = |i: u16| format!("127.0.0.1:{}", run.metrics_base + i);
    assert!(wait_until(Duration::from_secs(60), || (0..4).all(|i| http_get(&metrics(i), "/healthz").is_some())), "services did not come up");
    let session = garbage_session(&run);
    let mut seen = std::collections::HashSet::new();
    let mut expect = Vec::new();
    let all = wait_until(Duration::from_secs(40), || {
        expect = send_hostile(&session, name);
        for (i, topic, reason) in &expect {
            let counted = http_get(&metrics(*i), "/metrics").is_some_and(|t| {
                t.lines().any(|l| {
                    l.starts_with("roved_rejected_messages_total")
                        && l.contains(&format!("topic=\"roved/{name}/{topic}\""))
                        && l.contains(&format!("reason=\"{reason}\""))
                })
            });
            if counted {
                seen.insert((*i, *topic, *reason));
            }
        }
        seen.len() == expect.len()
    });
    session.close().wait().unwrap();
    // The counters as they stand (RELIABILITY.md quotes them).
    for i in 0..4 {
        for l in http_get(&metrics(i), "/metrics").unwrap_or_default().lines().filter(|l| l.starts_with("roved_rejected_messages_total")) {
            eprintln!("service {i}: {l}");
        }
    }
    let missing: Vec<_> = expect.iter().filter(|e| !seen.contains(e)).collect();
    assert!(all, "not counted: {missing:?}");
    // The run finishes as if nothing had been sent.
    finish(&run, child);
    let s = summary(&run, name);
    assert_eq!(fig(&s, "learner", "received"), 3000.0);
    assert_eq!(fig(&s, "oracle", "oracle_used"), 50.0, "the budget exact: no hostile query was charged");
    let ledger = std::fs::read_to_string(run.dir.0.join("runs").join(name).join("oracle-ledger.jsonl")).unwrap();
    assert_eq!(ledger.lines().count(), 50);
    for (svc, code) in s["exit_codes"].as_object().unwrap() {
        assert_eq!(code.as_i64(), Some(0), "{svc} exit code: no hostile message stopped a service");
    }
}

#[test]
fn pebble_end_to_end_over_zenoh_with_garbage_on_every_input() {
    let name = "e2e";
    let (run, child) = start(name);
    // Services: oracle, router, learner, actor on metrics ports base+0..3.
    let metrics = |i: u16| format!("127.0.0.1:{}", run.metrics_base + i);
    assert!(
        wait_until(Duration::from_secs(60), || (0..4).all(|i| http_get(&metrics(i), "/healthz").is_some())),
        "services did not come up; see {}",
        run.dir.0.display()
    );
    // Each service counts what it drops, per topic. Services subscribe a
    // moment after /healthz is up (the actor first starts Meta-World), so
    // the garbage is repeated until every counter moved.
    let expect = [(0, "transitions"), (0, "oracle/query"), (1, "router/label"), (2, "transitions"), (3, "control"), (3, "weights/policy")];
    let counted = |i: u16, topic: &str| {
        let label = format!("topic=\"roved/{name}/{topic}\"");
        http_get(&metrics(i), "/metrics").and_then(|t| metric(&t, "roved_malformed_messages_total", &label)).is_some_and(|v| v >= 1.0)
    };
    // A counter once seen stays seen: the tiny run may end soon after.
    // One session for all of it: the tiny run can be over in seconds, and
    // each counter must be scraped while its service is still up.
    let session = garbage_session(&run);
    let mut errors = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let all_counted = wait_until(Duration::from_secs(40), || {
        errors.extend(send_garbage(&session, name));
        for (i, topic) in &expect {
            if counted(*i, topic) {
                seen.insert((*i, *topic));
            }
        }
        seen.len() == expect.len()
    });
    session.close().wait().unwrap();
    let missing: Vec<_> = expect.iter().filter(|e| !seen.contains(e)).collect();
    assert!(all_counted, "garbage not counted on {missing:?}");
    assert!(errors.len() >= 2, "router and oracle answer a malformed query with an error: {errors:?}");
    assert!(errors.iter().all(|e| e.contains("malformed")), "{errors:?}");

    // The run still finishes, and finishes right.
    let out = finish(&run, child);
    let rd = run.dir.0.join("runs").join(name);
    let summary = summary(&run, name);
    let fig = |svc: &str, f: &str| fig(&summary, svc, f);
    // Every transition reached the learner, in order.
    assert_eq!(fig("learner", "received"), 3000.0);
    assert_eq!(fig("learner", "env_steps"), 3000.0);
    assert_eq!(fig("learner", "rejected_transitions"), 0.0);
    // Labelled pairs came back and the reward model's loss fell.
    assert!(fig("learner", "prefs") >= 40.0, "{summary}");
    assert!(fig("learner", "reward_rounds") >= 4.0);
    assert!(fig("learner", "reward_last_loss") < fig("learner", "reward_first_loss"), "{summary}");
    // The oracle budget held exactly: 20 initial + 12 + 12 + 6 = 50.
    assert_eq!(fig("oracle", "oracle_used"), 50.0);
    assert_eq!(fig("learner", "oracle_used"), 50.0);
    let ledger = std::fs::read_to_string(rd.join("oracle-ledger.jsonl")).unwrap();
    assert_eq!(ledger.lines().count(), 50);
    // Run directory: config, one metrics row per evaluation, plot, logs, checkpoint.
    let csv = std::fs::read_to_string(rd.join("metrics.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().skip(1).collect();
    assert_eq!(rows.len(), 2, "{csv}");
    assert!(rows[0].starts_with("1500,") && rows[1].starts_with("3000,"), "{csv}");
    for f in ["config.toml", "success.png", "logs/learner.log", "logs/actor.log", "checkpoints/final/actor.safetensors"] {
        assert!(rd.join(f).exists(), "{f} missing");
    }
    assert!(out.contains("plot: "), "{out}");
    for (svc, code) in summary["exit_codes"].as_object().unwrap() {
        assert_eq!(code.as_i64(), Some(0), "{svc} exit code");
    }
}

#[test]
fn a_stopped_run_resumes_from_its_checkpoint() {
    let name = "resume";
    let run = Run::new(name, 5);
    // First half: 1500 of the 3000 steps (one feedback round after warm-up at 500, one at 1100).
    finish(&run, train(&run, name, &["--set", "run.total_env_steps=1500"]));
    let first = summary(&run, name);
    assert_eq!(fig(&first, "learner", "env_steps"), 1500.0);
    assert_eq!(fig(&first, "oracle", "oracle_used"), 32.0);
    // Second half, resumed with the run's own config and a longer horizon.
    let out = finish(&run, train(&run, name, &["--resume", "--set", "run.total_env_steps=3000"]));
    assert!(out.contains("plot: "), "{out}");
    let s = summary(&run, name);
    assert_eq!(fig(&s, "learner", "received"), 3000.0, "the actor went on at step 1500");
    assert_eq!(fig(&s, "learner", "rejected_transitions"), 0.0);
    assert!(fig(&s, "learner", "prefs") >= 40.0, "old preferences were kept and new rounds labelled: {s}");
    assert_eq!(fig(&s, "oracle", "oracle_used"), 50.0, "the budget holds across the restart");
    let rd = run.dir.0.join("runs").join(name);
    assert_eq!(std::fs::read_to_string(rd.join("oracle-ledger.jsonl")).unwrap().lines().count(), 50);
    let csv = std::fs::read_to_string(rd.join("metrics.csv")).unwrap();
    let steps: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(steps, ["1500", "3000"], "{csv}");
    let log = std::fs::read_to_string(rd.join("logs/learner.log")).unwrap();
    assert!(log.contains("resumed from"), "{log}");
    // Nothing to resume is a clear error.
    let out = Command::new(bin_dir().join("roved")).current_dir(&run.dir.0).args(["train", "--resume", "--name", "nothing"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("config.toml"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn bad_config_and_bad_task_stop_at_start_up_with_the_fix() {
    let out = Command::new(bin_dir().join("roved-learner")).args(["--config", "/nonexistent/run.toml"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/run.toml") && err.contains("--config"), "{err}");

    let out = Command::new(bin_dir().join("roved-oracle")).args(["--set", "teacher.preset=wise"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("wise"));

    let dir = tempdir::Dir::new("badtask");
    let out = Command::new(bin_dir().join("roved-actor"))
        .current_dir(&dir.0)
        .args(["--set", "env.task=\"nope-v3\"", "--venv"])
        .arg(venv())
        .args(["--listen", &format!("tcp/127.0.0.1:{}", free_ports(1))])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope-v3") && err.contains("Invalid MT env name"), "{err}");

    // `roved train` refuses the task before any service starts.
    let out = Command::new(bin_dir().join("roved"))
        .current_dir(&dir.0)
        .args(["train", "--name", "badtask", "--set", "env.task=\"not-a-task-v3\""])
        .args(["--set", &format!("python.venv={:?}", venv().display().to_string()), "--set", "run.runs_dir=\"runs\""])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("\"not-a-task-v3\" is not a Meta-World v3 task") && err.contains("drawer-close-v3"), "{err}");
    assert!(!dir.0.join("runs/badtask/logs/actor.log").exists(), "no service was started");

    // A labeller without its VLE weights names the file and the fix.
    let out = Command::new(bin_dir().join("roved-labeller"))
        .current_dir(&dir.0)
        .args(["--set", "vle.weights=\"/nonexistent/vle.safetensors\"", "--listen", &format!("tcp/127.0.0.1:{}", free_ports(1))])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/vle.safetensors") && err.contains("missing") && err.contains("roved vle pretrain"), "{err}");
}

#[test]
fn a_service_that_leaves_early_is_reported_at_once_and_never_hangs_the_run() {
    // Long enough that the run is still going when the router leaves, also
    // on an idle machine (a tiny run of 3,000 steps can end in 10 s).
    let run = Run::new("early", 5);
    let mut child = train(&run, "early", &["--set", "run.total_env_steps=20000"]);
    let dir = run.dir.0.clone();
    // Once the learner has taken steps, the router stops cleanly (exit 0).
    assert!(wait_until(Duration::from_secs(120), || std::fs::read_to_string(dir.join("runs/early/logs/actor.log"))
        .is_ok_and(|l| l.contains("learner's run control"))));
    std::thread::sleep(Duration::from_secs(2));
    let pid = pid_of(&dir, &["roved-router"]).expect("the router runs");
    // SAFETY: a signal to a process this test's launcher started.
    unsafe { libc::kill(pid, libc::SIGTERM) };
    let Some(status) = wait_exit(&mut child, Duration::from_secs(90)) else {
        let _ = child.kill();
        panic!("the launcher waited on after the router left; see {}", dir.display())
    };
    // The learner gives up the rounds it cannot have labelled and may still
    // finish; either way the launcher said at once that the router left.
    let out = std::fs::read_to_string(dir.join("launcher0.out")).unwrap();
    let err = std::fs::read_to_string(dir.join("launcher0.err")).unwrap();
    assert!(out.contains("service router exited (code 0) before the run's end"), "{out}\n{err}");
    assert!(status.success() || err.contains("service router exited before the run's end"), "{out}\n{err}");
}

#[test]
fn a_killed_oracle_router_and_actor_are_started_again_and_the_run_completes_within_budget() {
    let run = Run::new("restart", 5);
    let child = train(&run, "restart", &["--set", "run.total_env_steps=20000"]);
    let dir = run.dir.0.clone();
    let out = || std::fs::read_to_string(dir.join("launcher0.out")).unwrap_or_default();
    assert!(wait_until(Duration::from_secs(120), || std::fs::read_to_string(dir.join("runs/restart/logs/actor.log"))
        .is_ok_and(|l| l.contains("learner's run control"))));
    std::thread::sleep(Duration::from_secs(2));
    // All three at once: the run is still going, however fast the machine.
    let services = ["roved-actor", "roved-oracle", "roved-router"];
    let pids: Vec<i32> = services.iter().map(|s| pid_of(&dir, &[s]).unwrap_or_else(|| panic!("{s} runs"))).collect();
    for pid in &pids {
        // SAFETY: a signal to a process this test's launcher started.
        unsafe { libc::kill(*pid, libc::SIGKILL) };
    }
    for (service, pid) in services.iter().zip(pids) {
        let name = service.trim_start_matches("roved-");
        assert!(wait_until(Duration::from_secs(30), || out().contains(&format!("service {name} exited with signal: 9"))), "{}", out());
        assert!(wait_until(Duration::from_secs(30), || pid_of(&dir, &[service]).is_some_and(|p| p != pid)), "{service} started again");
    }
    finish(&run, child);
    let s = summary(&run, "restart");
    assert_eq!((s["restarts"]["oracle"].as_u64(), s["restarts"]["actor"].as_u64(), s["restarts"]["router"].as_u64()), (Some(1), Some(1), Some(1)), "{s}");
    assert_eq!(fig(&s, "learner", "received"), 20000.0, "the new actor went on where the learner was");
    let ledger = std::fs::read_to_string(dir.join("runs/restart/oracle-ledger.jsonl")).unwrap().lines().count() as f64;
    assert!(ledger <= 50.0 && fig(&s, "oracle", "oracle_used") == ledger, "the budget holds across the restart: {s}");
    // Steps sent while the gateway was down were fetched from the actor's
    // log when a query needed them: no pair was unavailable.
    assert_eq!(fig(&s, "oracle", "unavailable"), 0.0, "{s}");
    assert!(fig(&s, "learner", "prefs") >= ledger, "every label bought is trained on: {s}");
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_with_a_new_actor_or_the_run_says_why_it_cannot() {
    // With checkpoints: the learner resumes, a new actor goes on from its
    // checkpoint's step, and the run completes within its budget.
    let run = Run::new("relearn", 5);
    let child = train(&run, "relearn", &["--set", "run.total_env_steps=9000", "--set", "run.checkpoint_every=1000"]);
    let dir = run.dir.0.clone();
    let latest = dir.join("runs/relearn/checkpoints/latest/state.json");
    assert!(wait_until(Duration::from_secs(120), || latest.exists()), "a first checkpoint");
    let pid = pid_of(&dir, &["roved-learner"]).expect("the learner runs");
    // SAFETY: a signal to a process this test's launcher started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    finish(&run, child);
    let s = summary(&run, "relearn");
    assert_eq!((s["restarts"]["learner"].as_u64(), s["restarts"]["actor"].as_u64()), (Some(1), None), "{s}");
    assert_eq!(fig(&s, "learner", "received"), 9000.0);
    let log = std::fs::read_to_string(dir.join("runs/relearn/logs/learner.log")).unwrap();
    assert!(log.contains("resumed from") && log.contains("label journal replayed"), "{log}");
    let ledger = std::fs::read_to_string(dir.join("runs/relearn/oracle-ledger.jsonl")).unwrap().lines().count() as f64;
    assert!(ledger <= 50.0 && fig(&s, "oracle", "oracle_used") == ledger, "{s}");
    // Every label bought is trained on: rounds answered after the
    // checkpoint come from the journal, a round the SIGKILL cut off is
    // asked again and answered from the ledger.
    assert!(fig(&s, "learner", "prefs") >= ledger, "labels lost across the restart: {s}");

    // Without a checkpoint it cannot resume: the run stops and says so.
    // The run is long enough that the kill lands before its end, which
    // writes a checkpoint: on a fast machine the tiny run's 3,000 steps
    // were over within the 3 s the test waits after the learner starts.
    let run = Run::new("nockpt", 5);
    let mut child = train(&run, "nockpt", &["--set", "run.checkpoint_every=0", "--set", "run.total_env_steps=1000000"]);
    let dir = run.dir.0.clone();
    assert!(wait_until(Duration::from_secs(120), || pid_of(&dir, &["roved-learner"]).is_some()));
    std::thread::sleep(Duration::from_secs(3));
    // SAFETY: as above.
    unsafe { libc::kill(pid_of(&dir, &["roved-learner"]).unwrap(), libc::SIGKILL) };
    assert!(wait_exit(&mut child, Duration::from_secs(60)).is_some(), "the launcher stops");
    let err = std::fs::read_to_string(dir.join("launcher0.err")).unwrap();
    assert!(err.contains("before its first checkpoint") && err.contains("run.checkpoint_every = 0"), "{err}");
}

#[test]
fn a_run_with_authentication_on_trains_and_a_peer_without_credentials_cannot_stop_it() {
    let run = Run::new("auth", 5);
    let users = run.dir.0.join("zenoh-users");
    let lines: String = ["actor", "learner", "router", "oracle", "labeller", "monitor"].iter().map(|u| format!("{u}:pw-{u}-7f3a\n")).collect();
    std::fs::write(&users, lines).unwrap();
    let users_set = format!("zenoh.users_file={:?}", users.display().to_string());
    let child = train(&run, "auth", &["--set", "zenoh.auth=true", "--set", &users_set]);
    let dir = run.dir.0.clone();
    assert!(wait_until(Duration::from_secs(120), || std::fs::read_to_string(dir.join("runs/auth/logs/actor.log"))
        .is_ok_and(|l| l.contains("learner's run control"))));
    // A peer with no credentials connects to every service and says stop.
    let session = garbage_session(&run);
    let keys = roved_proto::Keys::new("auth").unwrap();
    let stop = roved_proto::RunControl { allowed_env_steps: 3000, start_seq: 0, start_episode: 0, stop: true, learner_epoch: 1 };
    for _ in 0..20 {
        session.put(keys.control(), roved_proto::encode(&stop)).wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    session.close().wait().unwrap();
    finish(&run, child);
    let s = summary(&run, "auth");
    assert_eq!(fig(&s, "learner", "received"), 3000.0, "the run went on to its end: {s}");
    assert_eq!(fig(&s, "oracle", "oracle_used"), 50.0, "{s}");
    // No password reached a file the run wrote.
    let passwords: Vec<String> = ["actor", "learner", "router", "oracle", "labeller", "monitor"].iter().map(|u| format!("pw-{u}-7f3a")).collect();
    for entry in files_under(&dir.join("runs/auth")) {
        let bytes = std::fs::read(&entry).unwrap();
        for p in &passwords {
            assert!(!bytes.windows(p.len()).any(|w| w == p.as_bytes()), "{p} in {}", entry.display());
        }
    }
}

#[test]
fn the_scripted_teacher_keeps_the_configured_pace_and_the_budget() {
    // 30 queries a minute: the 50 labels of the run cannot all be answered
    // within the first minute, however the rounds fall.
    let run = Run::new("pace", 5);
    let child = train(&run, "pace", &["--set", "oracle.requests_per_minute=30", "--set", "feedback.label_timeout_s=150.0"]);
    finish(&run, child);
    let s = summary(&run, "pace");
    assert_eq!(fig(&s, "oracle", "oracle_used"), 50.0, "{s}");
    assert!(fig(&s, "oracle", "limit_wait_s") > 0.0, "queries waited for the limit: {s}");
    assert!(s["wall_s"].as_f64().unwrap() > 60.0, "50 labels at 30 a minute took more than a minute: {s}");
}

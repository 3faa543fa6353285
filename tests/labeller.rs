//! Labeller replicas end to end: the actor sends simulator
//! states, the router spreads frame jobs over two replicas by load, the
//! learner stores each frame's embedding with its transition. One replica
//! is killed with SIGKILL mid-run: its in-flight jobs go to the other, and
//! at the end every transition has exactly one embedding. The replicas
//! render at their lowered priority (`vle.nice`).

use roved_tests::*;
use std::time::Duration;

#[test]
fn a_replica_killed_mid_run_loses_no_frame_and_embeds_none_twice() {
    let name = "replicas";
    // Processes: labeller-0, labeller-1, router, learner, actor, launcher
    // (ports for 8).
    let run = Run::new(name, 8);
    let weights = workspace_root().join("services/vle/weights/roved-vle.safetensors");
    let steps = 1500u64;
    let sets = [
        "run.method=\"sac-gt\"".to_string(),
        format!("run.total_env_steps={steps}"),
        "vle.replicas=2".into(),
        format!("vle.weights={:?}", weights.display().to_string()),
        "vle.frames_per_job=10".into(),
        "vle.drain_timeout_s=240.0".into(),
    ];
    let mut extra = Vec::new();
    for s in &sets {
        extra.push("--set");
        extra.push(s.as_str());
    }
    let child = train(&run, name, &extra);
    let metrics = |i: u16| format!("127.0.0.1:{}", run.metrics_base + i);
    let frames = |i: u16| http_get(&metrics(i), "/metrics").and_then(|t| metric(&t, "roved_labeller_frames_total", "backbone=\"roved\"")).unwrap_or(0.0);
    // Both replicas have work done before one goes.
    assert!(wait_until(Duration::from_secs(120), || frames(0) >= 20.0 && frames(1) >= 20.0), "both replicas should embed frames; see {}", run.dir.0.display());
    let rd = run.dir.0.join("runs").join(name);
    // The launcher runs it in the test's directory with `--instance labeller-0`.
    let pid = pid_of(&run.dir.0, &["roved-labeller", "labeller-0"]).expect("labeller-0's process");
    // vle.nice (10 by default): the worker thread and the render context's
    // threads it made run lowered; the messaging threads do not.
    let threads = thread_niceness(pid);
    let at = |prefix: &str| threads.iter().filter(|(n, _)| n.starts_with(prefix)).map(|&(_, v)| v).collect::<Vec<_>>();
    let (render, tokio) = (at("llvmpipe"), at("tokio-rt"));
    assert!(!render.is_empty() && render.iter().all(|&v| v == 10), "render threads at niceness 10: {threads:?}");
    assert!(!tokio.is_empty() && tokio.iter().all(|&v| v == 0), "messaging threads as started: {threads:?}");
    assert!(at("roved-labeller").contains(&10), "the worker thread lowered: {threads:?}");
    // The one that goes has a job in flight (the router's view; index 2 is
    // the router), checked last so that the kill follows at once.
    let in_flight = || http_get(&metrics(2), "/metrics").and_then(|t| metric(&t, "roved_router_frame_jobs_in_flight", "replica=\"labeller-0\"")).unwrap_or(0.0);
    assert!(wait_until(Duration::from_secs(120), || in_flight() >= 1.0), "labeller-0 should be given jobs; see {}", run.dir.0.display());
    // SAFETY: a signal to a process this test's launcher started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let killed_after = frames(1);

    let out = finish(&run, child);
    assert!(out.contains("labeller replica labeller-0 left"), "{out}");
    let s = summary(&run, name);
    let f = |svc: &str, k: &str| fig(&s, svc, k);
    assert_eq!(f("learner", "received"), steps as f64);
    // Every transition has its frame embedding, stored once.
    assert_eq!(f("learner", "embedded"), steps as f64, "{s}");
    assert_eq!(f("learner", "embeddings_stored"), steps as f64, "{s}");
    assert_eq!(f("learner", "embedding_missing"), 0.0);
    assert_eq!(f("learner", "embedding_duplicates"), 0.0, "no frame embedded twice into the buffer");
    assert_eq!((f("learner", "embedding_unknown"), f("learner", "embedding_malformed")), (0.0, 0.0));
    assert_eq!(f("learner", "embedding_dim"), 128.0);
    // The router published each frame once and re-sent the dead replica's work.
    assert_eq!(f("router", "frames_published"), steps as f64);
    assert!(f("router", "jobs_resent") >= 1.0, "the killed replica had jobs in flight: {s}");
    assert!(f("labeller-1", "frames") > killed_after, "the survivor did the rest");

    // The final checkpoint holds the embeddings with their transitions:
    // unit vectors, not all alike.
    let bytes = std::fs::read(rd.join("checkpoints/latest/buffers.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let embedded = st.tensor("embedded").unwrap();
    assert_eq!(embedded.shape(), [steps as usize]);
    assert!(embedded.data().iter().all(|&b| b == 1));
    let e = st.tensor("embeddings").unwrap();
    assert_eq!(e.shape(), [steps as usize, 128]);
    let v: Vec<f32> = roved_proto::le::decode(e.data());
    let rows: Vec<&[f32]> = v.chunks_exact(128).collect();
    for r in &rows {
        let n: f32 = r.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-3, "norm^2 {n}");
    }
    let cos = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    assert!(cos(rows[0], rows[400]) < 0.9999, "frames of different steps embed differently");
}

//! End to end with Gemini as the oracle: a tiny PEBBLE run over real Zenoh
//! on real Meta-World whose gateway sends the segments' rendered frames to
//! a local stand-in of Gemini's REST API (the product's client, unchanged).
//! The stand-in answers as a model judging the two images would, from
//! what they show: the frame whose gripper is nearer the drawer's handle
//! wins. This test renders every state the actor sends, by the gateway's
//! rules, and knows each frame's step, and so its observation, by its
//! PNG's hash. (Not by the step's reward: drawer-close's reward is 0 at
//! every step whose action opens the gripper, which no image shows, so
//! about half the pairs of a young policy tie.) It also throws a 429 storm,
//! a 503 and, after a number of paid comparisons, the per-day quota; and
//! the gateway is SIGKILLed in the middle of the run.

use base64::Engine as _;
use roved_gemini_standin::{Canned, Seen, StandIn};
use roved_proto::{decode, StateBatch, TransitionBatch};
use roved_tests::*;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use zenoh::Wait;

const KEY: &str = "AIza-e2e-secret-5b1c9d";
const RPM: usize = 24;
const STORM: usize = 5;
const PAID_BEFORE_QUOTA: usize = 14;
const IMAGE: usize = 32;

/// What the test knows of the run: how good each step's observation looks
/// ([`looks`]), and which steps each rendered frame shows (steps a few
/// millimetres apart can render to the same 32x32 PNG).
#[derive(Default)]
struct Truth {
    looks: HashMap<(u32, u64), f32>,
    frames: HashMap<[u8; 32], Vec<(u32, u64)>>,
}

type Shared = Arc<(Mutex<Truth>, Condvar)>;
type Unsure = Arc<Mutex<HashMap<&'static str, usize>>>;

fn sha(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// How good an observation looks: minus the distance from the gripper
/// (obs 0..3) to the drawer's handle (obs 4..7), which the frame of the
/// observation shows.
fn looks(obs: &[f32]) -> f32 {
    -obs[0..3].iter().zip(&obs[4..7]).map(|(h, o)| (h - o) * (h - o)).sum::<f32>().sqrt()
}

/// How long the stand-in waits for the test's renderer to catch up with
/// the actor before it answers "unsure": the renderer renders every state
/// of both tests' runs on one thread, and under load it fell behind by
/// 20 s once and (at a 50 s wait) again. The runs' gateways wait
/// [`GEMINI_TIMEOUT`] for an answer.
const RENDER_WAIT: Duration = Duration::from_secs(180);
const GEMINI_TIMEOUT: &str = "gemini.timeout_s=240.0";
/// How long a run may take, answers that waited for the renderer included.
const RUN_WAIT: Duration = Duration::from_secs(600);

/// How good the step a base64 PNG shows looks, waiting up to
/// [`RENDER_WAIT`] for the test's renderer; or why the stand-in cannot
/// tell.
fn looks_of(truth: &Shared, image: &str) -> Result<f32, &'static str> {
    const UNRENDERED: &str = "frames not rendered within the wait";
    let png = base64::engine::general_purpose::STANDARD.decode(image).map_err(|_| "images not in base64")?;
    let h = sha(&png);
    let (lock, cv) = &**truth;
    let known = |t: &Truth| t.frames.get(&h).is_some_and(|steps| steps.iter().all(|s| t.looks.contains_key(s)));
    let (t, _) = cv.wait_timeout_while(lock.lock().unwrap(), RENDER_WAIT, |t| !known(t)).unwrap();
    let looks: Vec<f32> = t.frames.get(&h).ok_or(UNRENDERED)?.iter().map(|s| t.looks.get(s).copied().ok_or(UNRENDERED)).collect::<Result<_, _>>()?;
    match looks[..] {
        [first, ..] if looks.iter().all(|&l| l == first) => Ok(first),
        _ => Err("frames shown by steps that look different"),
    }
}

/// Gemini as the test plays it.
struct Script {
    truth: Shared,
    calls: usize,
    paid: usize,
    /// While set, every call gets a 503 (nothing is paid).
    paused: Arc<AtomicBool>,
    /// 429s the first calls get; paid comparisons before the per-day
    /// quota; how long each answer takes.
    storm: usize,
    quota_after: Option<usize>,
    latency: Duration,
    /// "Unsure" answers, by why.
    unsure: Unsure,
}

const OVERLOADED: &str = r#"{"error":{"code":503,"message":"The model is overloaded. Please try again later.","status":"UNAVAILABLE"}}"#;

impl Script {
    fn respond(&mut self, seen: &Seen) -> Canned {
        if self.paused.load(Ordering::SeqCst) {
            return Canned::new(503, OVERLOADED);
        }
        self.calls += 1;
        if self.calls <= self.storm {
            return Canned::rate_limited("0.3s");
        }
        if self.storm > 0 && self.calls == self.storm + 3 {
            return Canned::new(503, OVERLOADED);
        }
        if self.quota_after.is_some_and(|q| self.paid >= q) {
            return Canned::quota_per_day();
        }
        let images = seen.images();
        if images.len() == 2 {
            let (l, r) = (looks_of(&self.truth, &images[0]), looks_of(&self.truth, &images[1]));
            let verdict = match (l, r) {
                (Ok(l), Ok(r)) if l > r => "0",
                (Ok(l), Ok(r)) if r > l => "1",
                (l, r) => {
                    let why = l.and(r).err().unwrap_or("steps that look equally good");
                    *self.unsure.lock().unwrap().entry(why).or_default() += 1;
                    "-1"
                }
            };
            return Canned::text(&format!("Comparing the two images against the goal. VERDICT {verdict}")).slow(self.latency);
        }
        // The second step: the comparison's verdict, as the model would.
        let text = seen.text();
        match text.split("VERDICT ").nth(1).and_then(|t| t.split_whitespace().next()) {
            Some(v) => {
                self.paid += 1;
                Canned::text(v).slow(self.latency)
            }
            None => Canned::new(400, r#"{"error":{"code":400,"message":"Request contains an invalid argument.","status":"INVALID_ARGUMENT"}}"#),
        }
    }
}

/// Comparisons the stand-in was paid for: its 200s to a comparison's second
/// step, the one that carries no images.
fn paid(seen: &[Seen]) -> usize {
    seen.iter().filter(|r| r.status == 200 && r.images().is_empty()).count()
}

/// Calls that met the spent per-day quota: the 429s after the first
/// `STORM` calls' rate limits.
fn quota_hits(seen: &[Seen]) -> usize {
    seen.iter().skip(STORM).filter(|r| r.status == 429).count()
}

/// This process's one renderer, shared by its tests: Python and
/// Meta-World run on one thread of a process, and a second rendering env
/// made after the first would render black.
fn renderer() -> roved_oracle::render::Renderer {
    static RENDERER: std::sync::OnceLock<roved_oracle::render::Renderer> = std::sync::OnceLock::new();
    RENDERER
        .get_or_init(|| {
            let camera = roved_sim::Camera::square("corner", IMAGE);
            roved_oracle::render::Renderer::start("drawer-close-v3", camera, &venv(), "egl").unwrap()
        })
        .clone()
}

/// The test's view of a run: its session, subscribers and render thread.
struct Watch {
    session: zenoh::Session,
    subs: Vec<zenoh::pubsub::Subscriber<()>>,
    render: std::thread::JoinHandle<()>,
    /// Set when the view ends: the render thread drops the state batches
    /// still queued (nothing reads their frames once the run is over).
    closing: Arc<AtomicBool>,
}

impl Watch {
    /// Ends the view: the render thread ends after the batch it is
    /// rendering (a backlog behind it, on a loaded machine, is dropped),
    /// and is joined (waiting at most 120 s, so that a stuck renderer fails
    /// the test instead of hanging it), so that no frame is being rendered
    /// while the process exits.
    fn close(self) {
        self.closing.store(true, Ordering::SeqCst);
        for sub in self.subs {
            sub.undeclare().wait().unwrap();
        }
        self.session.close().wait().unwrap();
        assert!(wait_until(Duration::from_secs(120), || self.render.is_finished()), "the test's render thread did not end within 120 s");
        self.render.join().unwrap();
    }
}

/// Follows the transitions and states of a run of `procs` processes: their
/// observations, and the frames the gateway will render, hashed.
fn watch(run: &Run, name: &str, truth: Shared, procs: u16) -> Watch {
    let z = roved_runtime::config::ZenohSection { connect: (0..procs).map(|i| format!("tcp/127.0.0.1:{}", run.base + i)).collect(), ..Default::default() };
    let session = zenoh::open(roved_runtime::args::zenoh_config(&z).unwrap()).wait().unwrap();
    let keys = roved_proto::Keys::new(name).unwrap();
    let t = truth.clone();
    let transitions = session
        .declare_subscriber(keys.transitions())
        .callback(move |s| {
            if let Ok(b) = decode::<TransitionBatch>(&s.payload().to_bytes()) {
                let (lock, cv) = &*t;
                let mut t = lock.lock().unwrap();
                for tr in &b.transitions {
                    t.looks.insert((b.actor, tr.seq), looks(&tr.obs.0));
                }
                cv.notify_all();
            }
        })
        .wait()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel::<StateBatch>();
    let states = session
        .declare_subscriber(keys.states())
        .callback(move |s| {
            if let Ok(b) = decode::<StateBatch>(&s.payload().to_bytes()) {
                let _ = tx.send(b);
            }
        })
        .wait()
        .unwrap();
    let closing = Arc::new(AtomicBool::new(false));
    let stop = closing.clone();
    let render = std::thread::spawn(move || {
        let renderer = renderer();
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        for b in rx.iter().take_while(|_| !stop.load(Ordering::SeqCst)) {
            let snaps = b.frames.iter().map(|f| roved_sim::SimSnapshot { scene: b.scene.0.clone(), state: f.state.0.clone() }).collect();
            let pngs = rt.block_on(renderer.pngs(snaps)).unwrap();
            let (lock, cv) = &*truth;
            let mut t = lock.lock().unwrap();
            for (f, png) in b.frames.iter().zip(pngs) {
                t.frames.entry(sha(&png)).or_default().push((b.actor, f.seq));
            }
            cv.notify_all();
        }
    });
    Watch { session, subs: vec![transitions, states], render, closing }
}

/// Every oracle label of the run's decision log against how good the
/// segment's step looks (segments of one step): asserts they agree and
/// returns how many there were, and the largest oracle share of a round.
fn oracle_labels_agree(dir: &std::path::Path, truth: &Shared) -> (usize, usize) {
    let t = truth.0.lock().unwrap();
    let (mut checked, mut rounds) = (0, HashMap::<u64, usize>::new());
    for line in std::fs::read_to_string(dir.join("decisions.jsonl")).unwrap().lines() {
        let d: serde_json::Value = serde_json::from_str(line).unwrap();
        if d["decision"] == "oracle" {
            *rounds.entry(d["request_id"].as_u64().unwrap()).or_default() += 1;
        }
        let Some(label) = d["oracle_label"].as_f64() else { continue };
        let step = |side: &str| t.looks[&(d[side]["actor"].as_u64().unwrap() as u32, d[side]["start_seq"].as_u64().unwrap())];
        let want = if step("right") > step("left") { 1.0 } else { 0.0 };
        assert_eq!(label, want, "{d}");
        checked += 1;
    }
    (checked, rounds.values().copied().max().unwrap_or(0))
}

/// No file of the run holds the key.
fn key_nowhere(dir: &std::path::Path) {
    for f in files_under(dir) {
        let bytes = std::fs::read(&f).unwrap();
        assert!(!bytes.windows(KEY.len()).any(|w| w == KEY.as_bytes()), "the key in {}", f.display());
    }
}

#[test]
fn a_gemini_run_learns_from_answers_on_the_right_frames_within_the_pace_the_quota_and_the_budget() {
    let truth: Shared = Arc::default();
    let paused = Arc::new(AtomicBool::new(false));
    let unsure: Unsure = Arc::default();
    let mut script = Script {
        truth: truth.clone(),
        calls: 0,
        paid: 0,
        paused: paused.clone(),
        storm: STORM,
        quota_after: Some(PAID_BEFORE_QUOTA),
        latency: Duration::ZERO,
        unsure: unsure.clone(),
    };
    let standin = StandIn::serve(move |seen| script.respond(seen));
    let run = Run::new("gemini", 5);
    let (endpoint, rpm) = (format!("gemini.endpoint={:?}", standin.base), format!("oracle.requests_per_minute={RPM}"));
    let size = format!("gemini.image_size={IMAGE}");
    let sets =
        ["oracle.backend=\"gemini\"", &endpoint, &size, &rpm, "reward.segment_len=1", "gemini.attempts=8", GEMINI_TIMEOUT, "feedback.label_timeout_s=600.0"];
    let extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", s]).collect();
    let child = train_with_env(&run, "gemini", &extra, &[("GEMINI_API_KEY", KEY)]);
    let watching = watch(&run, "gemini", truth.clone(), 5);
    // SIGKILL the gateway after 6 paid comparisons, once the calls in
    // flight have come back (503s meanwhile) and every step the stand-in
    // answered is in the cache: nothing is paid and lost with the process,
    // what it was paid for is on disk. A call that reached the stand-in
    // before the pause can still be waiting there for its frames to be
    // rendered (and then be answered 200 to a dead gateway), so the
    // stand-in must also have answered every call it took.
    let paid_now = |s: &StandIn| paid(&s.seen.lock().unwrap());
    assert!(wait_until(Duration::from_secs(240), || paid_now(&standin) >= 6), "6 comparisons paid");
    paused.store(true, Ordering::SeqCst);
    std::thread::sleep(Duration::from_millis(1500));
    let cache = run.dir.0.join("runs/gemini/oracle-cache.jsonl");
    let stored = || {
        let seen = standin.seen.lock().unwrap();
        let answered = |steps: usize| seen.iter().filter(|r| r.status == 200 && r.images().len() == steps).count();
        let text = std::fs::read_to_string(&cache).unwrap_or_default();
        let first_steps = text.lines().filter(|l| l.contains(r#""answer":"compared""#)).count();
        standin.idle() && (first_steps, text.lines().count() - first_steps) == (answered(2), answered(0))
    };
    assert!(wait_until(RENDER_WAIT + Duration::from_secs(60), stored), "the steps Gemini answered reach the cache");
    let pid = pid_of(&run.dir.0, &["roved-oracle"]).expect("the gateway runs");
    // SAFETY: a signal to a process this test's launcher started.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    std::thread::sleep(Duration::from_millis(500));
    paused.store(false, Ordering::SeqCst);
    finish_within(&run, child, RUN_WAIT);
    watching.close();
    let s = summary(&run, "gemini");
    let dir = run.dir.0.join("runs/gemini");

    // The run went on to its end after the crash and the quota, with what
    // it had.
    assert_eq!(s["restarts"]["oracle"].as_u64(), Some(1), "{s}");
    assert_eq!(fig(&s, "learner", "received"), 3000.0, "{s}");
    assert_eq!(fig(&s, "oracle", "exhausted"), 1.0, "{s}");
    let seen = standin.seen.lock().unwrap().clone();
    assert!(seen.iter().all(|r| r.api_key.as_deref() == Some(KEY)), "every call carries the key in its header");
    assert!(seen.iter().all(|r| r.request_line.starts_with("POST /v1beta/models/gemini-2.0-flash:generateContent ")));

    // Each comparison was paid once and charged once, across the crash:
    // the stand-in's answered second steps, the cache's lines and the
    // ledger agree.
    let paid = paid(&seen);
    assert_eq!(paid, PAID_BEFORE_QUOTA, "comparisons answered before the quota");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(dir.join("oracle-cache.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let cached = lines.iter().filter(|l| l["answer"] != "compared").count();
    assert_eq!(cached, paid);
    assert_eq!(fig(&s, "oracle", "oracle_used") as usize, cached, "{s}");
    let mut asked: Vec<Vec<String>> = seen.iter().filter(|r| r.status == 200).map(Seen::images).filter(|i| i.len() == 2).collect();
    let n = asked.len();
    asked.sort();
    asked.dedup();
    assert_eq!(asked.len(), n, "the same two images were answered twice");

    // The limit held in every minute, the storm and the retries included
    // (the stand-in sees arrivals, a few milliseconds after the gateway's
    // starts: the window here is 59.5 s); after the quota the gateway
    // stopped asking (at most its in-flight calls met it too).
    let mut at: Vec<_> = seen.iter().map(|r| r.at).collect();
    at.sort();
    assert!(at.len() > RPM, "{} calls: the limit was never tested", at.len());
    for w in at.windows(RPM + 1) {
        let span = w[RPM].duration_since(w[0]);
        assert!(span >= Duration::from_millis(59_500), "{} calls within {span:?}", RPM + 1);
    }
    let most = (0..at.len()).map(|i| at[i..].iter().take_while(|t| t.duration_since(at[i]) < Duration::from_millis(59_500)).count()).max().unwrap_or(0);
    println!("Gemini calls {}, most in any 59.5 s: {most} (limit {RPM} a minute)", at.len());
    let quota_hits = quota_hits(&seen);
    assert!((1..=4).contains(&quota_hits), "{quota_hits} calls met the spent quota (4 in flight at most)");

    // Every oracle label the learner got is the ground truth's on the
    // segment's step: the right frames, in the right order.
    let (checked, _) = oracle_labels_agree(&dir, &truth);
    let preferences = lines.iter().filter(|l| l["answer"] == "left" || l["answer"] == "right").count();
    assert_eq!(checked, preferences, "every answered pair is in the decision log");
    println!("oracle labels checked {checked} of {paid} paid; unsure answers {:?}", unsure.lock().unwrap());
    assert!(checked >= 7, "{checked} oracle labels checked; unsure answers (waiting {RENDER_WAIT:?} for frames): {:?}", unsure.lock().unwrap());

    key_nowhere(&dir);
}

#[test]
fn a_roved_run_asks_gemini_for_its_uncertain_share_only_and_takes_the_truths_answers() {
    let truth: Shared = Arc::default();
    // The per-day quota comes after the first round's 20 and one more.
    let mut script = Script {
        truth: truth.clone(),
        calls: 0,
        paid: 0,
        paused: Arc::default(),
        storm: STORM,
        quota_after: Some(21),
        latency: Duration::ZERO,
        unsure: Arc::default(),
    };
    let standin = StandIn::serve(move |seen| script.respond(seen));
    // labeller-0, oracle, router, learner, actor, launcher.
    let run = Run::new("gemini-roved", 6);
    let weights = workspace_root().join("services/vle/weights/roved-vle.safetensors");
    let (endpoint, size, weights) =
        (format!("gemini.endpoint={:?}", standin.base), format!("gemini.image_size={IMAGE}"), format!("vle.weights={:?}", weights.display().to_string()));
    let sets = [
        "oracle.backend=\"gemini\"",
        &endpoint,
        &size,
        &weights,
        "run.method=\"roved\"",
        "vle.replicas=1",
        "vle.frames_per_job=20",
        "vle.drain_timeout_s=240.0",
        "reward.segment_len=1",
        "feedback.pairs_per_round=24",
        GEMINI_TIMEOUT,
        "feedback.label_timeout_s=600.0",
    ];
    let extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", *s]).collect();
    let child = train_with_env(&run, "gemini-roved", &extra, &[("GEMINI_API_KEY", KEY)]);
    let watching = watch(&run, "gemini-roved", truth.clone(), 6);
    finish_within(&run, child, RUN_WAIT);
    watching.close();
    let s = summary(&run, "gemini-roved");
    let dir = run.dir.0.join("runs/gemini-roved");
    assert_eq!(fig(&s, "learner", "received"), 3000.0, "{s}");
    let used = fig(&s, "oracle", "oracle_used") as usize;
    let (checked, most) = oracle_labels_agree(&dir, &truth);
    // The first round (20 pairs) is the oracle's; later ones give it at
    // most a quarter of their 24 pairs.
    assert!(most <= 20, "{most} oracle pairs in one round");
    let rounds: Vec<serde_json::Value> =
        std::fs::read_to_string(dir.join("decisions.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let vle = rounds.iter().filter(|d| d["decision"] == "vle" || d["decision"] == "vle-flipped").count();
    // Every preference Gemini gave is in the decision log, equal to the
    // truth (steps that look equally good are answered "-1": skipped).
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(dir.join("oracle-cache.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let preferences = lines.iter().filter(|l| l["answer"] == "left" || l["answer"] == "right").count();
    assert!(vle > 0 && used < 50 && checked == preferences && checked >= 5, "VLE labels {vle}, oracle queries {used}, checked {checked} of {preferences}");
    // Paid once, charged once, and never past the quota.
    let cached = lines.iter().filter(|l| l["answer"] != "compared").count();
    let seen = standin.seen.lock().unwrap();
    let paid = paid(&seen);
    assert_eq!((used, cached), (paid, paid), "{s}");
    // The gateway counts itself exhausted exactly when a call met the
    // spent quota (a 429 after the storm's). Whether a run meets it
    // depends on how many pairs its later rounds leave uncertain: with
    // none or one, 20 or 21 are paid and no call meets it. The test above
    // meets it every time.
    assert!(paid <= 21, "{paid} comparisons paid past the quota");
    let quota_hits = quota_hits(&seen);
    println!("comparisons paid {paid}, calls that met the quota {quota_hits}");
    assert_eq!(fig(&s, "oracle", "exhausted"), f64::from(u8::from(quota_hits > 0)), "{quota_hits} calls met the quota; {s}");
    key_nowhere(&dir);
}

/// The benchmark of BENCHMARKS.md ("Gemini's latency"): a tiny `pebble`
/// and a tiny `roved` run, each asking a stand-in that takes 2.5 s a call
/// (about 5 s a comparison, as Gemini did for RL-VLM-F), same budget;
/// prints each run's wall time, oracle queries and time spent waiting for
/// labels. `cargo test --workspace --test gemini -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_wall_time_of_pebble_and_roved_at_five_seconds_a_comparison() {
    let weights = workspace_root().join("services/vle/weights/roved-vle.safetensors");
    let weights = format!("vle.weights={:?}", weights.display().to_string());
    for (method, procs) in [("pebble", 5u16), ("roved", 6)] {
        let truth: Shared = Arc::default();
        let mut script = Script {
            truth: truth.clone(),
            calls: 0,
            paid: 0,
            paused: Arc::default(),
            storm: 0,
            quota_after: None,
            latency: Duration::from_millis(2500),
            unsure: Arc::default(),
        };
        let standin = StandIn::serve(move |seen| script.respond(seen));
        let name = format!("latency-{method}");
        let run = Run::new(&name, procs);
        let (endpoint, size, m) = (format!("gemini.endpoint={:?}", standin.base), format!("gemini.image_size={IMAGE}"), format!("run.method={method:?}"));
        let mut sets = vec!["oracle.backend=\"gemini\"", &endpoint, &size, &m, "reward.segment_len=1", "feedback.label_timeout_s=600.0"];
        if method == "roved" {
            sets.extend(["vle.replicas=1", &weights, "vle.frames_per_job=20", "vle.drain_timeout_s=240.0"]);
        }
        let extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", *s]).collect();
        let t0 = std::time::Instant::now();
        let mut child = train_with_env(&run, &name, &extra, &[("GEMINI_API_KEY", KEY)]);
        let watching = watch(&run, &name, truth, procs);
        let Some(status) = wait_exit(&mut child, Duration::from_secs(1800)) else { panic!("{name} did not finish") };
        assert!(status.success(), "{name} failed; see {}", run.dir.0.display());
        watching.close();
        let s = summary(&run, &name);
        let calls = standin.seen.lock().unwrap().len();
        println!(
            "{method}: wall {:.0} s (launcher {:.0} s), oracle queries {}, Gemini calls {calls}, learner waiting for labels {:.0} s, env steps {}",
            t0.elapsed().as_secs_f64(),
            s["wall_s"].as_f64().unwrap_or(0.0),
            fig(&s, "oracle", "oracle_used"),
            fig(&s, "learner", "label_wait_s"),
            fig(&s, "learner", "received"),
        );
    }
}

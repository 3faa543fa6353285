//! roved-learner: wires [`roved_learner::Learner`] to Zenoh.
//!
//! In: transitions, frame embeddings (when the run renders frames). Out:
//! policy weights, run control (flow control for the actor), label requests
//! to the router, heartbeats.

use anyhow::Context;
use clap::Parser;
use roved_learner::{Learner, Work};
use roved_proto::{
    encode, FrameEmbeddings, LabelBatch, ModelKind, RunControl, TransitionBatch, WeightSnapshot, META_WORLD_ACTION_DIM,
    META_WORLD_OBS_DIM,
};
use roved_runtime::{service::decode_reply, Service, ServiceArgs};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(about = "roved learner: SAC, PEBBLE reward learning, weight publishing")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Continue from the run directory's `checkpoints/latest`.
    #[arg(long)]
    resume: bool,
}

type Figures = Arc<Mutex<(Vec<(String, f64)>, bool)>>;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("learner", &args.service).await?;
    let keys = svc.keys.clone();

    let (tx, rx) = mpsc::channel::<TransitionBatch>();
    let _sub = svc.subscribe(keys.transitions(), move |b: TransitionBatch| drop(tx.send(b))).await?;
    // Frame embeddings are stored as they come; SAC never waits for them.
    let (etx, erx) = mpsc::channel::<FrameEmbeddings>();
    let _emb = svc.subscribe(keys.embeddings(), move |e: FrameEmbeddings| drop(etx.send(e))).await?;

    let figures: Figures = Arc::new(Mutex::new((vec![], false)));
    let f = figures.clone();
    svc.spawn_heartbeat(move || f.lock().unwrap().clone());

    if svc.config.run.method.needs_oracle() && !svc.wait_for_services(&["router", "oracle"]).await {
        svc.close().await;
        return Ok(());
    }
    let svc = Arc::new(svc);
    let s2 = svc.clone();
    let resume = args.resume;
    let result = tokio::task::spawn_blocking(move || run(&s2, Inbox { transitions: rx, embeddings: erx }, figures, resume)).await?;
    if let Err(e) = &result {
        tracing::error!(error = %e, "learner failed");
    }
    // Let the last control/heartbeat go out, then close.
    tokio::time::sleep(Duration::from_millis(300)).await;
    if let Ok(svc) = Arc::try_unwrap(svc) {
        svc.close().await;
    }
    result
}

/// What the subscriptions hand the learner thread.
struct Inbox {
    transitions: mpsc::Receiver<TransitionBatch>,
    embeddings: mpsc::Receiver<FrameEmbeddings>,
}

impl Inbox {
    /// Stores everything that has arrived.
    fn drain(&self, learner: &mut Learner) -> anyhow::Result<()> {
        while let Ok(b) = self.transitions.try_recv() {
            learner.add_transitions(&b)?;
        }
        while let Ok(e) = self.embeddings.try_recv() {
            learner.add_embeddings(&e);
        }
        Ok(())
    }
}

/// At the end of a run that renders frames: waits (at most `timeout`) for
/// the embeddings still in flight, so that the final checkpoint has them.
fn wait_for_embeddings(inbox: &Inbox, learner: &mut Learner, timeout: Duration) -> anyhow::Result<()> {
    let end = Instant::now() + timeout;
    loop {
        inbox.drain(learner)?;
        let missing = learner.missing_embeddings();
        if missing == 0 {
            return Ok(());
        }
        if Instant::now() >= end {
            tracing::warn!(missing, "frames still without embeddings after {timeout:?}; checkpointing without them");
            return Ok(());
        }
        if let Ok(e) = inbox.embeddings.recv_timeout(Duration::from_millis(50)) {
            learner.add_embeddings(&e);
        }
    }
}

fn run(svc: &Service, inbox: Inbox, figures: Figures, resume: bool) -> anyhow::Result<()> {
    let rx = &inbox.transitions;
    let cfg = &svc.config;
    let keys = &svc.keys;
    roved_nn::set_threads(cfg.compute.threads);
    let mut learner = Learner::new(cfg, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM)?;
    let checkpoints = svc.run_dir.join("checkpoints");
    let latest = checkpoints.join("latest");
    if resume {
        learner.load_checkpoint(&latest)?;
        tracing::info!(steps = learner.processed(), updates = learner.sac.updates(), prefs = learner.prefs.len(), "resumed from {}", latest.display());
    }
    let (start_seq, start_episode) = (learner.received(), learner.next_episode());
    let session = &svc.session;
    let put = |key: String, bytes: Vec<u8>| {
        if let Err(e) = session.put(key, bytes).wait() {
            tracing::warn!(error = %e, "publish failed");
        }
    };
    let started = Instant::now();
    let mut clock = Clock::default();
    let mut last_control = Instant::now() - Duration::from_secs(1);
    let every = cfg.run.checkpoint_every;
    let mut next_checkpoint = if every > 0 { (learner.processed() / every + 1) * every } else { u64::MAX };
    let mut finished = false;
    let publish_weights = |learner: &Learner| -> anyhow::Result<()> {
        let snap = WeightSnapshot {
            kind: ModelKind::Policy,
            version: learner.sac.updates(),
            env_steps: learner.processed(),
            tensors: learner.sac.actor_snapshot()?,
        };
        put(keys.policy_weights(), encode(&snap));
        Ok(())
    };

    while !svc.shutdown.is_triggered() {
        let t = Instant::now();
        inbox.drain(&mut learner)?;
        clock.ingest += t.elapsed();
        if last_control.elapsed() > Duration::from_millis(100) {
            let t = Instant::now();
            let control = RunControl { allowed_env_steps: learner.allowed_env_steps(), start_seq, start_episode, stop: finished };
            put(keys.control(), encode(&control));
            clock.publish += t.elapsed();
            last_control = Instant::now();
            update_figures(&figures, &learner, started, &clock, finished);
        }
        if finished {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        match learner.poll()? {
            Work::Idle => {
                let t = Instant::now();
                let got = rx.recv_timeout(Duration::from_millis(20));
                clock.idle += t.elapsed();
                if let Ok(b) = got {
                    let t = Instant::now();
                    learner.add_transitions(&b)?;
                    clock.ingest += t.elapsed();
                }
            }
            Work::Query(req) => {
                let t = Instant::now();
                let n = req.pairs.len();
                match ask_router(svc, &req) {
                    Ok(batch) => {
                        clock.label_wait += t.elapsed();
                        let stats = learner.apply_labels(&batch)?;
                        tracing::info!(
                            pairs = n,
                            labelled = batch.labels.iter().filter(|l| l.preference.is_some()).count(),
                            oracle_used = batch.oracle_used,
                            budget = batch.oracle_budget,
                            prefs = learner.prefs.len(),
                            ?stats,
                            "feedback round"
                        );
                    }
                    Err(e) => {
                        clock.label_wait += t.elapsed();
                        tracing::error!(error = %e, "feedback round failed; training goes on");
                        learner.abandon_labels();
                    }
                }
            }
            Work::Stepped { updates } => {
                if updates > 0 && learner.sac.updates() % cfg.sac.publish_every < updates {
                    let t = Instant::now();
                    publish_weights(&learner)?;
                    clock.publish += t.elapsed();
                }
                if learner.processed() >= next_checkpoint {
                    learner.save_checkpoint(&latest)?;
                    tracing::info!(steps = learner.processed(), "checkpoint");
                    next_checkpoint += every;
                }
            }
            Work::Finished => {
                if cfg.renders_frames() {
                    wait_for_embeddings(&inbox, &mut learner, Duration::from_secs_f64(cfg.vle.drain_timeout_s))?;
                }
                publish_weights(&learner)?;
                learner.save_checkpoint(&latest).context("saving the final checkpoint")?;
                learner.save_weights(&checkpoints.join("final")).context("saving final weights")?;
                tracing::info!(steps = learner.processed(), updates = learner.sac.updates(), "run finished");
                finished = true;
                update_figures(&figures, &learner, started, &clock, finished);
            }
        }
    }
    if !finished && !learner.awaiting_labels() {
        learner.save_checkpoint(&latest)?;
        tracing::info!(steps = learner.processed(), "checkpoint on shutdown; continue with `roved train --resume`");
    }
    Ok(())
}

fn ask_router(svc: &Service, req: &roved_proto::LabelRequest) -> anyhow::Result<LabelBatch> {
    let timeout = Duration::from_secs_f64(svc.config.feedback.label_timeout_s);
    let replies = svc
        .session
        .get(svc.keys.router_label())
        .payload(encode(req))
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("query router: {e}"))?;
    let reply = replies.recv().map_err(|_| anyhow::anyhow!("no reply from the router within {timeout:?}"))?;
    decode_reply::<LabelBatch>(&reply).map_err(|e| anyhow::anyhow!("router: {e}"))
}

/// Time of the learner thread outside the algorithm: waiting for
/// transitions, storing them, publishing, waiting for labels.
#[derive(Default)]
struct Clock {
    idle: Duration,
    ingest: Duration,
    publish: Duration,
    label_wait: Duration,
}

fn update_figures(figures: &Figures, l: &Learner, started: Instant, c: &Clock, finished: bool) {
    let first_loss = l.reward_history.first().map(|s| s.first_loss as f64).unwrap_or(f64::NAN);
    let last = l.reward_history.last().copied().unwrap_or_default();
    let t = l.timing;
    let v = vec![
        ("env_steps".to_string(), l.processed() as f64),
        ("received".into(), l.received() as f64),
        ("updates".into(), l.sac.updates() as f64),
        ("prefs".into(), l.prefs.len() as f64),
        ("oracle_used".into(), l.oracle_used as f64),
        ("oracle_budget".into(), l.oracle_budget as f64),
        ("reward_rounds".into(), l.reward_history.len() as f64),
        ("reward_first_loss".into(), first_loss),
        ("reward_last_loss".into(), last.last_loss as f64),
        ("reward_accuracy".into(), last.accuracy as f64),
        ("critic_loss".into(), l.last_update.critic_loss as f64),
        ("alpha".into(), l.last_update.alpha as f64),
        ("rejected_transitions".into(), l.rejected_transitions as f64),
        ("embedded".into(), l.replay.embedded() as f64),
        ("embedding_missing".into(), l.missing_embeddings() as f64),
        ("embeddings_stored".into(), l.embeddings.stored as f64),
        ("embedding_duplicates".into(), l.embeddings.duplicates as f64),
        ("embedding_unknown".into(), l.embeddings.unknown as f64),
        ("embedding_malformed".into(), l.embeddings.malformed as f64),
        ("embedding_dim".into(), l.replay.emb_dim() as f64),
        ("wall_s".into(), started.elapsed().as_secs_f64()),
        ("sac_s".into(), t.sac.as_secs_f64()),
        ("entropy_s".into(), t.entropy.as_secs_f64()),
        ("reward_train_s".into(), t.reward_train.as_secs_f64()),
        ("relabel_s".into(), t.relabel.as_secs_f64()),
        ("pair_sampling_s".into(), t.pair_sampling.as_secs_f64()),
        ("idle_s".into(), c.idle.as_secs_f64()),
        ("ingest_s".into(), c.ingest.as_secs_f64()),
        ("publish_s".into(), c.publish.as_secs_f64()),
        ("label_wait_s".into(), c.label_wait.as_secs_f64()),
    ];
    *figures.lock().unwrap() = (v, finished);
}

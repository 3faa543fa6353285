//! roved-learner: wires [`roved_learner::Driver`] to Zenoh.
//!
//! In: transitions, frame embeddings (when the run renders frames), label
//! batches (replies from the router). Out: policy weights, run control
//! (flow control for the actor), label requests, heartbeats.

use anyhow::Context;
use clap::Parser;
use roved_learner::admit::Admission;
use roved_learner::journal::Journal;
use roved_learner::metrics::RoundMetrics;
use roved_learner::{Driver, Inbox, LabelAnswer, Learner, Outbox};
use roved_proto::{
    encode, FrameEmbeddings, LabelBatch, LabelRequest, RunControl, TextEmbeddings, TextRequest, TransitionBatch, WeightSnapshot, META_WORLD_ACTION_DIM,
    META_WORLD_OBS_DIM,
};
use roved_runtime::service::Client;
use roved_runtime::{Service, ServiceArgs};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Duration;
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
    /// Continue from `checkpoints/latest` when the run directory has one,
    /// else start the run: what a container restarted by its policy, or
    /// brought up again on the same run volume, needs.
    #[arg(long, env = "ROVED_RESUME_IF_SAVED")]
    resume_if_saved: bool,
}

type Figures = Arc<Mutex<(Vec<(String, f64)>, bool)>>;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("learner", &args.service).await?;
    let keys = svc.keys.clone();

    let cfg = svc.config.clone();
    // The frame embeddings' size is the configured backbone's.
    let frame_dim = if cfg.run.method.needs_frames() || cfg.vle.replicas > 0 {
        let spec = roved_learner::backbone_spec(&cfg).context("vle.backbone")?;
        roved_vle::backbone::embed_dim(&spec)?
    } else {
        0
    };
    // Messages are checked before they are queued, and the queues are
    // bounded: a full one drops (and counts) what comes.
    let admit = Arc::new(Admission::new(&cfg, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM, frame_dim));
    let (batches, jobs) = roved_learner::admit::queue_bounds(&cfg);
    let (tx, transitions) = mpsc::sync_channel::<TransitionBatch>(batches);
    let (a, rejected, topic) = (admit.clone(), svc.metrics.rejected.clone(), keys.transitions());
    let _sub = svc
        .subscribe(topic.clone(), move |b: TransitionBatch| match a.transitions(&b) {
            Err(reason) => rejected.reject(&topic, reason, format_args!("transition batch of actor {} ({} steps)", b.actor, b.transitions.len())),
            Ok(()) => {
                if let Err(mpsc::TrySendError::Full(b)) = tx.try_send(b) {
                    rejected.reject(&topic, "queue_full", format_args!("transition batch of actor {} ({} steps)", b.actor, b.transitions.len()));
                }
            }
        })
        .await?;
    // Frame embeddings are stored as they come; SAC never waits for them.
    let (etx, embeddings) = mpsc::sync_channel::<FrameEmbeddings>(jobs);
    let (a, rejected, topic) = (admit.clone(), svc.metrics.rejected.clone(), keys.embeddings());
    let _emb = svc
        .subscribe(topic.clone(), move |e: FrameEmbeddings| match a.embeddings(&e) {
            Err(reason) => rejected.reject(&topic, reason, format_args!("embeddings of {} frames, size {}", e.seqs.len(), e.dim)),
            Ok(()) => {
                if let Err(mpsc::TrySendError::Full(e)) = etx.try_send(e) {
                    rejected.reject(&topic, "queue_full", format_args!("embeddings of {} frames", e.seqs.len()));
                }
            }
        })
        .await?;
    let (ltx, labels) = mpsc::channel::<LabelAnswer>();

    let figures: Figures = Arc::new(Mutex::new((vec![], false)));
    let f = figures.clone();
    svc.spawn_heartbeat(roved_learner::metrics::EXPORTS, move || f.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone());

    if svc.config.run.method.needs_oracle() && !svc.wait_for_services(&["router", "oracle"]).await {
        svc.close().await;
        return Ok(());
    }
    roved_nn::set_threads(cfg.compute.threads);
    let mut learner = Learner::new(&cfg, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM)?;
    if frame_dim > 0 {
        learner.expect_frame_embeddings(frame_dim)?;
    }
    if learner.needs_instruction() {
        let Some(text) = instruction(&svc).await? else {
            svc.close().await;
            return Ok(());
        };
        learner.set_instruction(text.data.0, &text.backbone).context("the task sentence's embedding")?;
    }
    let checkpoints = svc.run_dir.join("checkpoints");
    let journal_path = checkpoints.join("labels.journal");
    let (mut journal, rounds) = Journal::open(&journal_path).with_context(|| format!("label journal {}", journal_path.display()))?;
    let saved = checkpoints.join("latest/state.json").exists();
    if args.resume_if_saved {
        tracing::info!(run_dir = %svc.run_dir.display(), "{}", if saved { "a checkpoint is saved: resuming" } else { "no checkpoint saved: a new run" });
    }
    if args.resume || (args.resume_if_saved && saved) {
        let latest = checkpoints.join("latest");
        learner.load_checkpoint(&latest).with_context(|| format!("resuming from {}", latest.display()))?;
        tracing::info!(steps = learner.processed(), updates = learner.sac().updates(), prefs = learner.prefs().len(), "resumed from {}", latest.display());
        // Rounds answered after that checkpoint: their labels are taken
        // again, never bought again; a round asked and not answered is
        // asked again first.
        let mut taken = 0;
        for r in &rounds {
            taken += usize::from(learner.replay_round(r)? && r.batch.is_some());
        }
        let ask_again = learner.feedback().recovered();
        tracing::info!(rounds = taken, ask_again, prefs = learner.prefs().len(), oracle_used = learner.feedback().oracle_used(), "label journal replayed");
    } else {
        journal.clear().with_context(|| format!("label journal {}", journal_path.display()))?;
    }
    // From here on this process takes steps only with its own epoch.
    learner.begin_epoch(roved_learner::epochs::new_epoch());
    tracing::info!(epoch = learner.epoch(), from_step = learner.received(), "learner epoch");
    let mut out = ZenohOutbox {
        session: svc.session.clone(),
        keys: keys.clone(),
        client: svc.client(),
        runtime: tokio::runtime::Handle::current(),
        label_timeout: Duration::from_secs_f64(cfg.feedback.label_timeout_s),
        labels: ltx,
        figures,
        transition_bytes: svc.metrics.received_bytes.with_label_values(&[&keys.transitions()]),
        rounds: RoundMetrics::new(&svc.metrics),
    };
    let inbox = Inbox { transitions, embeddings, labels };
    let shutdown = svc.shutdown.clone();
    let result =
        tokio::task::spawn_blocking(move || Driver::new(&mut learner, &checkpoints).with_journal(journal).run(&inbox, &mut out, &|| shutdown.is_triggered()))
            .await?;
    if let Err(e) = &result {
        tracing::error!(error = %e, "learner failed");
    }
    // Let the last control/heartbeat go out, then close.
    tokio::time::sleep(Duration::from_millis(300)).await;
    svc.close().await;
    Ok(result?)
}

/// Asks a labeller replica for F_L(l), the task sentence's embedding
/// (`vle.instruction`, or the task's own sentence), every second until one
/// answers; `None` if the service is shut down first.
async fn instruction(svc: &Service) -> anyhow::Result<Option<TextEmbeddings>> {
    let cfg = &svc.config;
    let sentence = roved_vle::tasks::goal(&cfg.vle.instruction, &cfg.env.task)
        .with_context(|| format!("env.task = {:?} has no task sentence; set vle.instruction", cfg.env.task))?;
    let req = TextRequest { sentences: vec![sentence.clone()] };
    let mut tries = 0u32;
    loop {
        if svc.shutdown.is_triggered() {
            return Ok(None);
        }
        match svc.ask::<_, TextEmbeddings>(&svc.keys.labeller_text(), &req, Duration::from_secs(5)).await {
            Ok(t) if t.dim > 0 && t.data.0.len() == t.dim as usize => {
                tracing::info!(sentence, dim = t.dim, backbone = t.backbone, "task sentence embedded");
                return Ok(Some(t));
            }
            Ok(t) => anyhow::bail!("a labeller answered the task sentence with {} values of dimension {}", t.data.0.len(), t.dim),
            Err(e) => {
                tries += 1;
                if tries % 10 == 1 {
                    tracing::info!(error = %e, "waiting for a labeller to embed the task sentence");
                }
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// Publishes on the run's keys; label requests go to the router as tasks
/// on the async runtime, their answers back through a channel.
struct ZenohOutbox {
    session: zenoh::Session,
    keys: roved_proto::Keys,
    client: Client,
    runtime: tokio::runtime::Handle,
    label_timeout: Duration,
    labels: mpsc::Sender<LabelAnswer>,
    figures: Figures,
    /// Payload bytes received on the transitions key.
    transition_bytes: prometheus::IntCounter,
    rounds: RoundMetrics,
}

impl ZenohOutbox {
    fn put(&self, key: String, bytes: Vec<u8>) {
        if let Err(e) = self.session.put(key, bytes).wait() {
            tracing::warn!(error = %e, "publish failed");
        }
    }
}

impl Outbox for ZenohOutbox {
    fn control(&mut self, control: &RunControl) {
        self.put(self.keys.control(), encode(control));
    }

    fn weights(&mut self, snapshot: &WeightSnapshot) {
        self.put(self.keys.policy_weights(), encode(snapshot));
    }

    fn ask_labels(&mut self, request: &LabelRequest) {
        let (client, key, req, timeout, tx) = (self.client.clone(), self.keys.router_label(), request.clone(), self.label_timeout, self.labels.clone());
        self.runtime.spawn(async move {
            let answer = match client.ask::<_, LabelBatch>(&key, &req, timeout).await {
                Ok(batch) => LabelAnswer::Labels(batch),
                Err(e) => LabelAnswer::Failed { request_id: req.request_id, error: e.to_string() },
            };
            let _ = tx.send(answer);
        });
    }

    fn figures(&mut self, mut figures: Vec<(String, f64)>, finished: bool) {
        figures.push(("transition_bytes_received".into(), self.transition_bytes.get() as f64));
        *self.figures.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = (figures, finished);
    }

    fn round_taken(&mut self, batch: &LabelBatch, waited: Duration) {
        self.rounds.round(batch, waited);
    }
}

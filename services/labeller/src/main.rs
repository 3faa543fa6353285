//! roved-labeller: one VLE replica. Run any number of them; the router
//! follows their liveliness tokens and spreads frame jobs over them.
//!
//! In: frame jobs on its own queryable `roved/<run>/labeller/<instance>/embed`;
//! sentences to embed with the text tower on `roved/<run>/labeller/text`
//! (every replica serves it).
//! Out: the embeddings (the replies), heartbeats.

use anyhow::Context;
use clap::Parser;
use roved_labeller::{backbone_spec, camera, Worker, EXPORTS};
use roved_proto::{Floats, FrameJob, TextEmbeddings, TextRequest};
use roved_runtime::{Service, ServiceArgs};
use roved_sim::init_python;
use std::sync::{mpsc, Arc, Mutex};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(about = "roved labeller: renders frames from simulator state and embeds them with the VLE")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
}

type Reply<T> = tokio::sync::oneshot::Sender<Result<T, String>>;

/// Work for the worker thread, which owns the model.
enum Work {
    Frames(FrameJob, Reply<roved_proto::FrameEmbeddings>),
    Text(TextRequest, Reply<TextEmbeddings>),
}

/// The most sentences, and characters per sentence, one text request may hold.
const MAX_SENTENCES: usize = 64;
const MAX_SENTENCE_CHARS: usize = 2000;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("labeller", &args.service).await?;
    let cfg = svc.config.clone();
    // The worker thread owns Meta-World (its GL context) and the model;
    // a bad weights file or task stops the replica here, before it serves.
    let (jobs, inbox) = mpsc::channel::<Work>();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<anyhow::Result<(usize, &'static str)>>();
    let time = Arc::new(Mutex::new(roved_labeller::WorkTime::default()));
    let (t, instance) = (time.clone(), svc.instance.clone());
    let job_seconds = svc.metrics.histogram_vec(
        "labeller_job_seconds",
        "Time one frame job took, by phase (rendering the frames from their states, embedding them)",
        &["phase"],
        vec![0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0],
    );
    std::thread::spawn(move || {
        // Before the render context and the compute pool exist: their
        // threads take this thread's priority.
        if cfg.vle.nice > 0 {
            match roved_runtime::priority::set_this_thread_nice(cfg.vle.nice) {
                Ok(()) => tracing::info!(nice = cfg.vle.nice, "rendering and embedding at lowered priority (vle.nice)"),
                Err(e) => tracing::warn!(nice = cfg.vle.nice, "vle.nice not applied, rendering at the priority started with: {e}"),
            }
        }
        let made = (|| -> anyhow::Result<Worker> {
            let backbone = roved_vle::load(&backbone_spec(&cfg))
                .with_context(|| format!("vle.backbone = {:?}, vle.weights = {:?}", cfg.vle.backbone.as_str(), cfg.vle.weights))?;
            init_python(std::path::Path::new(&cfg.python.venv), &cfg.python.mujoco_gl)?;
            Worker::new(&cfg.env.task, camera(&cfg), backbone, &instance).with_context(|| format!("env.task = {:?}", cfg.env.task))
        })();
        let mut worker = match made {
            Ok(w) => {
                let _ = ready_tx.send(Ok((w.backbone().embed_dim(), w.backbone().name())));
                w
            }
            Err(e) => {
                let _ = ready_tx.send(Err(e));
                return;
            }
        };
        for work in inbox {
            match work {
                Work::Frames(job, reply) => {
                    let before = worker.time;
                    let r = worker.embed(&job).map_err(|e| e.to_string());
                    job_seconds.with_label_values(&["render"]).observe((worker.time.render - before.render).as_secs_f64());
                    job_seconds.with_label_values(&["embed"]).observe((worker.time.embed - before.embed).as_secs_f64());
                    *t.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = worker.time;
                    let _ = reply.send(r);
                }
                Work::Text(req, reply) => {
                    let sentences: Vec<&str> = req.sentences.iter().map(String::as_str).collect();
                    let b = worker.backbone();
                    let r = b
                        .embed_sentences(&sentences)
                        .map(|data| TextEmbeddings { dim: b.embed_dim() as u32, data: Floats(data), backbone: b.name().to_string() })
                        .map_err(|e| e.to_string());
                    let _ = reply.send(r);
                }
            }
        }
    });
    let (dim, backbone) = ready_rx.await.context("labeller worker thread")??;
    let key = svc.keys.labeller_embed(&svc.instance);
    let queryable = svc.queryable(&key).await?;
    let text_key = svc.keys.labeller_text();
    let text_queryable = svc.queryable(&text_key).await?;
    // Only now may the router send work: the model is loaded and the
    // queryable is up.
    let _ready =
        svc.session.liveliness().declare_token(svc.keys.labeller_ready(&svc.instance)).await.map_err(|e| anyhow::anyhow!("declare readiness token: {e}"))?;
    tracing::info!(backbone, dim, frame_size = svc.config.vle.frame_size(), "serving frame jobs");
    let t = time.clone();
    svc.spawn_heartbeat(EXPORTS, move || {
        let w = *t.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let v = vec![
            ("frames".to_string(), w.frames as f64),
            ("jobs".into(), w.jobs as f64),
            ("render_s".into(), w.render.as_secs_f64()),
            ("embed_s".into(), w.embed.as_secs_f64()),
            ("pid".into(), std::process::id() as f64),
        ];
        (v, false)
    });
    let frames = svc.metrics.counter_vec("labeller_frames_total", "Frames rendered and embedded", &["backbone"]);
    let (jobs, shutdown) = (&jobs, &svc.shutdown);
    // A replica whose worker thread stopped cannot serve: it exits (and its
    // readiness token goes), so the router sends its jobs elsewhere.
    let worker_gone = || {
        tracing::error!("the worker thread stopped; exiting");
        shutdown.trigger();
        "the worker thread stopped".to_string()
    };
    let texts = svc.serve_on(text_queryable, &text_key, |req: TextRequest| async move {
        if req.sentences.is_empty() || req.sentences.len() > MAX_SENTENCES || req.sentences.iter().any(|s| s.chars().count() > MAX_SENTENCE_CHARS) {
            return Err(format!("a text request holds 1 to {MAX_SENTENCES} sentences of at most {MAX_SENTENCE_CHARS} characters"));
        }
        let (reply_tx, reply_rx) = tokio::sync::oneshot::channel();
        jobs.send(Work::Text(req, reply_tx)).map_err(|_| worker_gone())?;
        reply_rx.await.map_err(|_| worker_gone())?
    });
    let framed = svc.serve_on(queryable, &key, |job: FrameJob| {
        let n = job.frames.len() as u64;
        let frames = &frames;
        async move {
            let (reply_tx, reply_rx) = tokio::sync::oneshot::channel();
            jobs.send(Work::Frames(job, reply_tx)).map_err(|_| worker_gone())?;
            match reply_rx.await {
                Ok(Ok(e)) => {
                    frames.with_label_values(&[backbone]).inc_by(n);
                    Ok(e)
                }
                Ok(Err(message)) => {
                    tracing::warn!(error = %message, "frame job failed");
                    Err(message)
                }
                Err(_) => Err(worker_gone()),
            }
        }
    });
    tokio::join!(framed, texts);
    svc.close().await;
    Ok(())
}

//! roved-labeller: one VLE replica. Run any number of them; the router
//! follows their liveliness tokens and spreads frame jobs over them.
//!
//! In: frame jobs on its own queryable `roved/<run>/labeller/<instance>/embed`.
//! Out: the frames' embeddings (the reply), heartbeats.

use anyhow::Context;
use clap::Parser;
use roved_labeller::{backbone_spec, camera, Worker};
use roved_proto::FrameJob;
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

type Reply = tokio::sync::oneshot::Sender<Result<roved_proto::FrameEmbeddings, String>>;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("labeller", &args.service).await?;
    let cfg = svc.config.clone();
    // The worker thread owns Meta-World (its GL context) and the model;
    // a bad weights file or task stops the replica here, before it serves.
    let (jobs, inbox) = mpsc::channel::<(FrameJob, Reply)>();
    let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<anyhow::Result<(usize, &'static str)>>();
    let time = Arc::new(Mutex::new(roved_labeller::WorkTime::default()));
    let (t, instance) = (time.clone(), svc.instance.clone());
    std::thread::spawn(move || {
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
        for (job, reply) in inbox {
            let r = worker.embed(&job).map_err(|e| e.to_string());
            *t.lock().unwrap() = worker.time;
            let _ = reply.send(r);
        }
    });
    let (dim, backbone) = ready_rx.await.context("labeller worker thread")??;
    let key = svc.keys.labeller_embed(&svc.instance);
    let queryable = svc.queryable(&key).await?;
    // Only now may the router send work: the model is loaded and the
    // queryable is up.
    let _ready =
        svc.session.liveliness().declare_token(svc.keys.labeller_ready(&svc.instance)).await.map_err(|e| anyhow::anyhow!("declare readiness token: {e}"))?;
    tracing::info!(backbone, dim, frame_size = svc.config.vle.frame_size(), "serving frame jobs");
    let t = time.clone();
    svc.spawn_heartbeat(move || {
        let w = *t.lock().unwrap();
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
    svc.serve_on(queryable, &key, |job: FrameJob| {
        let n = job.frames.len() as u64;
        let frames = &frames;
        async move {
            let (reply_tx, reply_rx) = tokio::sync::oneshot::channel();
            jobs.send((job, reply_tx)).map_err(|_| worker_gone())?;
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
    })
    .await;
    svc.close().await;
    Ok(())
}

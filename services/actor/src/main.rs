//! roved-actor: runs [`roved_actor::actor::Actor`] on real Meta-World and
//! wires it to Zenoh.
//!
//! In: policy weights, run control. Out: transitions, episode results,
//! evaluation results, heartbeats.

use anyhow::Context;
use clap::Parser;
use roved_actor::actor::{Actor, ControlCheck, Controls, Outgoing, SnapshotCheck, Take};
use roved_actor::gt_log::GtLog;
use roved_actor::metrics::ActorMetrics;
use roved_proto::{encode, GtLogRequest, RunControl, WeightSnapshot, META_WORLD_ACTION_DIM, META_WORLD_OBS_DIM};
use roved_runtime::{Service, ServiceArgs};
use roved_sim::{init_python, Env, MetaWorld};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

/// The exit code of an actor stopped by a new learner (EX_TEMPFAIL): a
/// supervisor (the launcher, a container's restart policy) starts it again.
const SUPERSEDED_EXIT: i32 = 75;

/// How long a finished actor waits for the learner to confirm its last
/// steps before it closes its session.
const LAST_STEPS_TIMEOUT: Duration = Duration::from_secs(30);

#[derive(Parser)]
#[command(about = "roved actor: real Meta-World with the current policy")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
    /// Actor id (distinct per actor of a run).
    #[arg(long, env = "ROVED_ACTOR_ID", default_value_t = 0)]
    actor_id: u32,
    /// The Python venv with metaworld (overrides python.venv).
    #[arg(long, env = "ROVED_VENV")]
    venv: Option<PathBuf>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("actor", &args.service).await?;
    let cfg = svc.config.clone();
    anyhow::ensure!(
        cfg.actor.known(args.actor_id),
        "--actor-id {} is not one of the run's actors 0..{}: raise actor.count in the config or give another id",
        args.actor_id,
        cfg.actor.count
    );
    let venv = args.venv.clone().unwrap_or_else(|| PathBuf::from(&cfg.python.venv));
    init_python(&venv, &cfg.python.mujoco_gl)?;
    // Make the envs first: a bad task name stops the actor at start-up.
    let env = MetaWorld::new(&cfg.env.task, cfg.run.seed, cfg.env.fixed_goal).with_context(|| format!("env.task = {:?}", cfg.env.task))?;
    let eval_env = MetaWorld::new(&cfg.env.task, cfg.run.seed + 1_000_003, cfg.env.fixed_goal)?;
    anyhow::ensure!(
        (env.obs_dim(), env.action_dim()) == (META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM),
        "unexpected Meta-World sizes {}x{}",
        env.obs_dim(),
        env.action_dim()
    );

    let controls = Arc::new(Controls::default());
    let got_control = Arc::new(tokio::sync::Notify::new());
    let (c, n, check, rejected, topic) = (controls.clone(), got_control.clone(), ControlCheck::new(&cfg), svc.metrics.rejected.clone(), svc.keys.control());
    let _control = svc
        .subscribe(topic.clone(), move |rc: RunControl| {
            if let Some(reason) = check.refusal(&rc) {
                rejected.reject(&topic, reason, format_args!("run control allowing {} steps from step {}", rc.allowed_env_steps, rc.start_seq));
                return;
            }
            if c.take(&rc) == Take::NowSuperseded {
                tracing::warn!(
                    start_seq = rc.start_seq,
                    "a new learner has taken over the run: stopping, so that an actor started anew takes the steps from its start"
                );
            }
            n.notify_one();
        })
        .await?;
    let (c, check, rejected, topic) =
        (controls.clone(), SnapshotCheck::new(&cfg, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM)?, svc.metrics.rejected.clone(), svc.keys.policy_weights());
    let _weights = svc
        .subscribe(topic.clone(), move |w: WeightSnapshot| {
            if let Some(reason) = check.refusal(&w, c.allowed_env_steps.load(Ordering::Relaxed)) {
                rejected.reject(&topic, reason, format_args!("policy snapshot version {} ({} tensors)", w.version, w.tensors.len()));
                return;
            }
            let mut slot = c.weights.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if slot.as_ref().is_none_or(|cur| w.version > cur.version) {
                *slot = Some(w);
            }
        })
        .await?;

    // The ground truth of every step taken, for a gateway that missed some.
    let gt_log = Arc::new(Mutex::new(GtLog::new(args.actor_id, cfg.run.total_env_steps)));
    let log = gt_log.clone();
    let _gt_served = svc
        .serve_in_callback(&svc.keys.actor_gt_log(&args.actor_id.to_string()), move |req: GtLogRequest| {
            log.lock().unwrap_or_else(std::sync::PoisonError::into_inner).answer(&req)
        })
        .await?;

    let steps = Arc::new(AtomicU64::new(0));
    // Set once the last step and the final evaluation are published.
    let finished = Arc::new(AtomicBool::new(false));
    let (s, f) = (steps.clone(), finished.clone());
    svc.spawn_heartbeat(&[], move || (vec![("env_steps".into(), s.load(Ordering::Relaxed) as f64)], f.load(Ordering::Relaxed)));

    // Start once the learner is there and has granted steps.
    tracing::info!("waiting for the learner's run control");
    tokio::select! {
        _ = got_control.notified() => {}
        _ = svc.shutdown.wait() => { svc.close().await; return Ok(()); }
    }

    let publisher = |key: String| svc.session.declare_publisher(key).congestion_control(CongestionControl::Block).wait();
    let (p_tr, p_st, p_ep, p_ev) = (
        publisher(svc.keys.transitions()).map_err(|e| anyhow::anyhow!("{e}"))?,
        publisher(svc.keys.states()).map_err(|e| anyhow::anyhow!("{e}"))?,
        publisher(svc.keys.episodes()).map_err(|e| anyhow::anyhow!("{e}"))?,
        publisher(svc.keys.eval()).map_err(|e| anyhow::anyhow!("{e}"))?,
    );
    let shutdown = svc.shutdown.clone();
    let actor_id = args.actor_id;
    let total = tokio::task::block_in_place(|| -> anyhow::Result<u64> {
        let (mut env, mut eval_env) = (env, eval_env);
        let is_down = || shutdown.is_triggered();
        let mut actor = Actor::new(&cfg, actor_id, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM, &controls, &is_down)?;
        let metrics = ActorMetrics::new(&svc.metrics);
        let mut out = |o: Outgoing| {
            metrics.observe(&o);
            let r = match &o {
                Outgoing::Transitions(b) => {
                    steps.store(b.transitions.last().map(|t| t.seq + 1).unwrap_or(0), Ordering::Relaxed);
                    gt_log.lock().unwrap_or_else(std::sync::PoisonError::into_inner).record(b);
                    p_tr.put(encode(b)).wait()
                }
                Outgoing::States(s) => p_st.put(encode(s)).wait(),
                Outgoing::Episode(e) => p_ep.put(encode(e)).wait(),
                Outgoing::Eval(e) => p_ev.put(encode(e)).wait(),
            };
            if let Err(e) = r {
                tracing::warn!(error = %e, "publish failed");
            }
        };
        let total = actor.run(&mut env, &mut eval_env, &mut out)?;
        finished.store(total >= cfg.run.total_env_steps && !controls.superseded.load(Ordering::Relaxed), Ordering::Relaxed);
        if !controls.wait_received(total, LAST_STEPS_TIMEOUT, &is_down) {
            tracing::warn!(steps = total, learner_has = controls.start_seq.load(Ordering::Relaxed), "the learner has not confirmed the last steps");
        }
        Ok(total)
    })?;
    tracing::info!(steps = total, "actor done");
    // Long enough for a heartbeat that says so.
    tokio::time::sleep(roved_runtime::service::HEARTBEAT_PERIOD + Duration::from_millis(200)).await;
    drop((p_tr, p_st, p_ep, p_ev));
    svc.close().await;
    if controls.superseded.load(Ordering::Relaxed) {
        std::process::exit(SUPERSEDED_EXIT);
    }
    Ok(())
}

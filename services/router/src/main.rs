//! roved-router: serves the learner's label requests. Decides per pair
//! (see [`roved_router::Plan`]), asks the oracle gateway for its share and
//! returns the merged labels. When the run renders frames, it also spreads
//! frame jobs over the labeller replicas ([`roved_router::frames`]).

use clap::Parser;
use roved_proto::{LabelRequest, OracleReply};
use roved_router::frames::{self, FrameFigures};
use roved_router::Plan;
use roved_runtime::{Service, ServiceArgs};
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(about = "roved router: per-pair routing of label requests")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Arc::new(Service::start("router", &args.service).await?);
    let routed = svc.metrics.counter_vec("router_pairs_total", "Pairs routed, by decision", &["decision"]);
    let failures = svc.metrics.counter_vec("router_oracle_failures_total", "Oracle requests that failed", &["reason"]);
    let figures = Arc::new(FrameFigures::default());
    let f = figures.clone();
    let state_bytes = svc.metrics.received_bytes.with_label_values(&[&svc.keys.states()]);
    svc.spawn_heartbeat(move || {
        let mut v = f.figures();
        v.push(("state_bytes_received".into(), state_bytes.get() as f64));
        (v, false)
    });
    let dispatch = svc.config.renders_frames().then(|| {
        let (svc, figures) = (svc.clone(), figures.clone());
        tokio::spawn(async move {
            if let Err(e) = frames::run(&svc, figures).await {
                tracing::error!(error = %e, "frame dispatch stopped");
            }
        })
    });
    let timeout = Duration::from_secs_f64(svc.config.feedback.label_timeout_s);
    let oracle_key = svc.keys.oracle_query();
    svc.serve(&svc.keys.router_label(), |req: LabelRequest| {
        let plan = Plan::oracle_only(&req);
        for (_, d) in &plan.decisions {
            routed.with_label_values(&[d.as_str()]).inc();
        }
        let (svc, failures, oracle_key) = (&svc, &failures, &oracle_key);
        async move {
            match svc.ask::<_, OracleReply>(oracle_key, &plan.oracle_request(req.request_id), timeout).await {
                Ok(reply) => Ok(plan.labels(req.request_id, &reply)),
                Err(e) => {
                    failures.with_label_values(&["oracle"]).inc();
                    tracing::error!(error = %e, request = req.request_id, "oracle request failed");
                    Err(format!("oracle: {e}"))
                }
            }
        }
    })
    .await?;
    if let Some(d) = dispatch {
        let _ = d.await;
    }
    if let Ok(svc) = Arc::try_unwrap(svc) {
        svc.close().await;
    }
    Ok(())
}

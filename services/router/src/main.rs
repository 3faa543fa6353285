//! roved-router: serves the learner's label requests. Decides per pair
//! (see [`roved_router::Plan`]), asks the oracle gateway for its share and
//! returns the merged labels. When the run renders frames, it also spreads
//! frame jobs over the labeller replicas ([`roved_router::frames`]).

use clap::Parser;
use roved_proto::{encode, ErrorReply, LabelRequest, OracleReply};
use roved_router::frames::{self, FrameFigures};
use roved_router::Plan;
use roved_runtime::{service::decode_reply, Service, ServiceArgs};
use std::sync::atomic::Ordering;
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
    let queryable = svc
        .session
        .declare_queryable(svc.keys.router_label())
        .await
        .map_err(|e| anyhow::anyhow!("declare queryable: {e}"))?;
    let figures = Arc::new(FrameFigures::default());
    let f = figures.clone();
    svc.spawn_heartbeat(move || {
        let g = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed) as f64;
        let v = vec![
            ("frames_published".to_string(), g(&f.frames_published)),
            ("jobs_published".into(), g(&f.jobs_published)),
            ("jobs_resent".into(), g(&f.jobs_resent)),
            ("stale_results".into(), g(&f.stale_results)),
            ("labeller_replicas".into(), g(&f.replicas)),
            ("jobs_queued".into(), g(&f.queued)),
            ("embedding_busy_s".into(), g(&f.busy_ms) / 1000.0),
        ];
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
    let topic = svc.keys.router_label();
    let timeout = Duration::from_secs_f64(svc.config.feedback.label_timeout_s);
    while let Some((query, req)) = svc.next_request::<LabelRequest>(&queryable, &topic).await {
        let plan = Plan::oracle_only(&req);
        for (_, d) in &plan.decisions {
            routed.with_label_values(&[d.as_str()]).inc();
        }
        match ask_oracle(&svc, &plan, req.request_id, timeout).await {
            Ok(reply) => {
                let batch = plan.labels(req.request_id, &reply);
                if let Err(e) = query.reply(query.key_expr().clone(), encode(&batch)).await {
                    tracing::warn!(error = %e, "reply to learner failed");
                }
            }
            Err(e) => {
                failures.with_label_values(&["oracle"]).inc();
                tracing::error!(error = %e, request = req.request_id, "oracle request failed");
                let _ = query.reply_err(encode(&ErrorReply { message: format!("oracle: {e}") })).await;
            }
        }
    }
    drop(queryable);
    if let Some(d) = dispatch {
        let _ = d.await;
    }
    if let Ok(svc) = Arc::try_unwrap(svc) {
        svc.close().await;
    }
    Ok(())
}

async fn ask_oracle(svc: &Service, plan: &Plan, request_id: u64, timeout: Duration) -> anyhow::Result<OracleReply> {
    let req = plan.oracle_request(request_id);
    let replies = svc
        .session
        .get(svc.keys.oracle_query())
        .payload(encode(&req))
        .timeout(timeout)
        .await
        .map_err(|e| anyhow::anyhow!("query: {e}"))?;
    let reply = replies.recv_async().await.map_err(|_| anyhow::anyhow!("no oracle reply within {timeout:?}"))?;
    decode_reply::<OracleReply>(&reply).map_err(anyhow::Error::msg)
}

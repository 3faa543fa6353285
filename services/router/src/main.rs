//! roved-router: serves the learner's label requests. Decides per pair
//! (see [`roved_router::Plan`]), asks the oracle gateway for its share and
//! returns the merged labels.

use clap::Parser;
use roved_proto::{encode, ErrorReply, LabelRequest, OracleReply};
use roved_router::Plan;
use roved_runtime::{service::decode_reply, Service, ServiceArgs};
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
    let svc = Service::start("router", &args.service).await?;
    let routed = svc.metrics.counter_vec("router_pairs_total", "Pairs routed, by decision", &["decision"]);
    let failures = svc.metrics.counter_vec("router_oracle_failures_total", "Oracle requests that failed", &["reason"]);
    let queryable = svc
        .session
        .declare_queryable(svc.keys.router_label())
        .await
        .map_err(|e| anyhow::anyhow!("declare queryable: {e}"))?;
    svc.spawn_heartbeat(|| (vec![], false));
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
    svc.close().await;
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

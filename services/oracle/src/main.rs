//! roved-oracle: the oracle gateway. Serves [`roved_proto::OracleRequest`]s
//! on its queryable with the scripted teacher, within the budget recorded
//! in its ledger; reads ground-truth rewards from the transition stream.

use anyhow::Context;
use clap::Parser;
use prometheus::IntCounterVec;
use roved_oracle::limiter::Limiter;
use roved_oracle::{
    ledger::Ledger,
    outcome_label,
    store::{GtStore, StoreLimits},
    teacher::{ScriptedTeacher, TeacherParams},
    Gateway,
};
use roved_proto::{GtLogReply, Keys, OracleOutcome, OracleReply, OracleRequest, TransitionBatch, TruthRequest};
use roved_runtime::metrics::Rejections;
use roved_runtime::service::Client;
use roved_runtime::{Service, ServiceArgs};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Meta-World episodes are 500 steps.
const EPISODE_LEN: f64 = 500.0;

#[derive(Parser)]
#[command(about = "roved oracle gateway: scripted teacher, budgeted and counted")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Service::start("oracle", &args.service).await?;
    let cfg = &svc.config;
    let params = TeacherParams::from_config(&cfg.teacher)?;
    let ledger_path = svc.run_dir.join(&cfg.oracle.ledger);
    let ledger = Ledger::open(&ledger_path)?;
    tracing::info!(ledger = %ledger_path.display(), used = ledger.used(), budget = cfg.oracle.budget, ?params, "oracle ready");
    let scale = cfg.reward.segment_len as f64 / EPISODE_LEN;
    let limits = StoreLimits { actors: cfg.actor.count, horizon: cfg.run.total_env_steps };
    let store = GtStore::open(&svc.run_dir.join("oracle-gt"), limits).with_context(|| format!("ground-truth store in {}", svc.run_dir.display()))?;
    let teacher = ScriptedTeacher::new(params, cfg.run.seed);
    let gateway = Arc::new(Mutex::new(Gateway::new(teacher, ledger, store, cfg.oracle.budget, cfg.reward.segment_len, scale)));

    let queries = svc.metrics.counter_vec("oracle_queries_total", "Oracle queries by backend and outcome", &["backend", "outcome"]);
    let used_gauge = svc.metrics.gauge("oracle_budget_used", "Oracle queries spent");
    let budget_gauge = svc.metrics.gauge("oracle_budget", "Oracle query budget");
    budget_gauge.set(cfg.oracle.budget as f64);
    used_gauge.set(lock(&gateway).used() as f64);

    let (g, rejected, topic) = (gateway.clone(), svc.metrics.rejected.clone(), svc.keys.transitions());
    let _sub = svc
        .subscribe(topic.clone(), move |b: TransitionBatch| {
            if let Err(r) = lock(&g).observe(&b) {
                rejected.reject(&topic, r.reason(), format_args!("transition batch of actor {} ({} steps)", b.actor, b.transitions.len()));
            }
        })
        .await?;

    let g = gateway.clone();
    let limit_wait = svc.metrics.counter("oracle_limit_wait_seconds_total", "Time queries waited for the rate and concurrency limits");
    let waited = limit_wait.clone();
    svc.spawn_heartbeat(move || {
        let mut figures = lock(&g).figures();
        figures.push(("limit_wait_s".into(), waited.get()));
        (figures, false)
    });

    let (truth_key, query_key) = (svc.keys.oracle_truth(), svc.keys.oracle_query());
    // The ground truth's labels for the router's decision log: free, and
    // never sent to the learner.
    let truth = svc.serve(&truth_key, |req: TruthRequest| std::future::ready(Ok::<_, String>(lock(&gateway).truth(&req))));
    let queries = Arc::new(Queries {
        gateway: gateway.clone(),
        client: svc.client(),
        keys: svc.keys.clone(),
        query_key: query_key.clone(),
        ledger_path,
        outcomes: queries,
        used_gauge,
        rejected: svc.metrics.rejected.clone(),
        fetched: svc.metrics.counter_vec(
            "oracle_gt_fetched_steps_total",
            "Ground-truth steps fetched from an actor's log (sent while the gateway was down)",
            &["actor"],
        ),
        limiter: Arc::new(Limiter::new(cfg.oracle.requests_per_minute, cfg.oracle.concurrency)),
        latency: svc.metrics.histogram_vec(
            "oracle_query_seconds",
            "Time the oracle took to judge one comparison",
            &["backend"],
            vec![0.001, 0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0],
        ),
        limit_wait,
    });
    let queries_served = svc.serve(&query_key, |req: OracleRequest| queries.clone().handle(req));
    let (a, b) = tokio::join!(queries_served, truth);
    a?;
    b?;
    svc.close().await;
    Ok(())
}

/// How long the gateway waits for an actor's log.
const GT_FETCH_TIMEOUT: Duration = Duration::from_secs(5);

/// What serving an oracle request needs.
struct Queries {
    gateway: Arc<Mutex<Gateway>>,
    client: Client,
    keys: Keys,
    query_key: String,
    ledger_path: PathBuf,
    outcomes: IntCounterVec,
    used_gauge: prometheus::Gauge,
    rejected: Rejections,
    fetched: IntCounterVec,
    limiter: Arc<Limiter>,
    latency: prometheus::HistogramVec,
    limit_wait: prometheus::Counter,
}

impl Queries {
    /// Fetches the steps the gateway missed from the actors' own logs (the
    /// lock is not held while asking), then answers within the budget.
    async fn handle(self: Arc<Self>, req: OracleRequest) -> Result<OracleReply, String> {
        let wanted = lock(&self.gateway).missing(&req);
        for (actor, ask) in wanted {
            let key = self.keys.actor_gt_log(&actor.to_string());
            match self.client.ask::<_, GtLogReply>(&key, &ask, GT_FETCH_TIMEOUT).await {
                Ok(reply) => match lock(&self.gateway).fill(actor, &ask, &reply) {
                    Ok(n) => self.fetched.with_label_values(&[&actor.to_string()]).inc_by(n as u64),
                    Err(r) => self.rejected.reject(&key, r.reason(), format_args!("log reply for steps {}+{}", ask.from_seq, ask.len)),
                },
                Err(e) => tracing::warn!(actor, from = ask.from_seq, len = ask.len, error = %e, "missed steps not fetched; their pairs are unavailable"),
            }
        }
        let (plan, backend) = {
            let mut g = lock(&self.gateway);
            (g.plan(&req), g.backend())
        };
        // The oracle's calls, under the limits and without the lock.
        let mut calls = tokio::task::JoinSet::new();
        for (i, ask) in plan.asks.iter().cloned().enumerate() {
            let (backend, limiter, latency, waited) = (backend.clone(), self.limiter.clone(), self.latency.clone(), self.limit_wait.clone());
            calls.spawn(async move {
                let admitted = limiter.admit().await;
                waited.inc_by(admitted.waited.as_secs_f64());
                let t = std::time::Instant::now();
                let outcome = backend.judge(&ask).await;
                latency.with_label_values(&[backend.label()]).observe(t.elapsed().as_secs_f64());
                (i, outcome)
            });
        }
        let mut judged = vec![OracleOutcome::Unavailable; plan.asks.len()];
        while let Some(done) = calls.join_next().await {
            match done {
                Ok((i, outcome)) => judged[i] = outcome,
                Err(e) => tracing::error!(error = %e, "an oracle call failed; its pair is unavailable (not charged)"),
            }
        }
        let answered = lock(&self.gateway).commit(plan, judged);
        match answered {
            Ok(a) => {
                for o in a.fresh {
                    self.outcomes.with_label_values(&[backend.label(), outcome_label(o)]).inc();
                }
                for (pair, reason) in a.dropped {
                    self.rejected.reject(&self.query_key, reason, format_args!("pair {pair} of request {}", req.request_id));
                }
                self.used_gauge.set(a.reply.used as f64);
                Ok(a.reply)
            }
            Err(e) => {
                tracing::error!(error = %e, ledger = %self.ledger_path.display(), "cannot write the ledger; refusing the request");
                Err(format!("ledger write failed: {e}"))
            }
        }
    }
}

/// The gateway, also after a panic elsewhere poisoned its lock: its ledger
/// is synced before every reply, so what it holds stays usable.
fn lock(g: &Mutex<Gateway>) -> std::sync::MutexGuard<'_, Gateway> {
    g.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

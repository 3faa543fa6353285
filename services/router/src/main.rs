//! roved-router: serves the learner's label requests. Decides per pair
//! (see [`roved_router::Plan`]), asks the oracle gateway for its share,
//! returns the merged labels and appends the round to
//! `runs/<name>/decisions.jsonl`. When the run renders frames, it also
//! spreads frame jobs over the labeller replicas ([`roved_router::frames`]).

use clap::Parser;
use rand::SeedableRng;
use roved_proto::{LabelRequest, OracleReply, TruthReply, TruthRequest};
use roved_router::frames::{self, FrameFigures};
use roved_router::{Agreement, Decision, OracleState, Plan, Rule};
use roved_runtime::config::{Method, OracleKind};
use roved_runtime::{Service, ServiceArgs};
use std::collections::VecDeque;
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Parser)]
#[command(about = "roved router: per-pair routing of label requests")]
struct Args {
    #[command(flatten)]
    service: ServiceArgs,
}

/// Plans kept so that a repeated request (a lost reply asked again) gets
/// the same decisions and is logged once.
const PLANS_KEPT: usize = 8;

/// What the router remembers between requests.
struct Routing {
    rng: rand_chacha::ChaCha8Rng,
    /// What the gateway last reported of its budget.
    budget: Option<OracleState>,
    plans: VecDeque<(roved_proto::LabelRequest, Plan)>,
    /// Requests whose round is in the decision log (the newest).
    logged: VecDeque<u64>,
    agreement: Agreement,
    /// The newest round's pairs per decision.
    last_round: [u64; 4],
    log: Option<std::fs::File>,
}

impl Routing {
    /// The plan of `req`: the one made before for the same request, or a
    /// new one.
    fn plan(&mut self, req: &LabelRequest, rule: &Rule) -> Result<Plan, roved_router::PlanError> {
        if let Some((_, p)) = self.plans.iter().find(|(r, _)| r == req) {
            return Ok(p.clone());
        }
        let left = self.budget.map(|b| b.left());
        let plan = Plan::decide(req, rule, left, &mut self.rng)?;
        if self.plans.len() == PLANS_KEPT {
            self.plans.pop_front();
        }
        self.plans.push_back((req.clone(), plan.clone()));
        Ok(plan)
    }

    /// Whether the round of `request_id` is answered for the first time
    /// (a repeat, e.g. after a failed oracle request, is logged once).
    fn first_answer(&mut self, request_id: u64) -> bool {
        if self.logged.contains(&request_id) {
            return false;
        }
        if self.logged.len() == PLANS_KEPT {
            self.logged.pop_front();
        }
        self.logged.push_back(request_id);
        true
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let svc = Arc::new(Service::start("router", &args.service).await?);
    let cfg = svc.config.clone();
    let routed = svc.metrics.counter_vec("router_pairs_total", "Pairs routed, by decision", &["decision"]);
    let round_pairs = svc.metrics.gauge_vec("router_round_pairs", "Pairs of the newest round, by decision", &["decision"]);
    let rounds = svc.metrics.counter_vec("router_rounds_total", "Label requests routed, by kind", &["kind"]);
    let agreement_gauge = svc.metrics.gauge_vec("router_truth_agreement", "Share of labels agreeing with the ground truth (scripted gateway)", &["labels"]);
    let failures = svc.metrics.counter_vec("router_oracle_failures_total", "Oracle requests that failed", &["reason"]);
    let refused = svc.metrics.counter_vec("router_requests_refused_total", "Label requests refused as malformed", &["reason"]);
    let log_path = svc.run_dir.join("decisions.jsonl");
    let log = roved_router::open_decision_log(&log_path).map_err(|e| anyhow::anyhow!("cannot open the decision log {}: {e}", log_path.display()))?;
    let routing = Arc::new(Mutex::new(Routing {
        rng: rand_chacha::ChaCha8Rng::seed_from_u64(cfg.run.seed ^ 0x0ac1e),
        budget: None,
        plans: VecDeque::new(),
        logged: VecDeque::new(),
        agreement: Agreement::default(),
        last_round: [0; 4],
        log: Some(log),
    }));
    let rule =
        Rule { oracle_fraction: cfg.filter.oracle_fraction, selection: cfg.filter.selection, random_oracle: cfg.run.method == Method::RovedRandomOracle };

    let figures = Arc::new(FrameFigures::default());
    let (f, r) = (figures.clone(), routing.clone());
    let state_bytes = svc.metrics.received_bytes.with_label_values(&[&svc.keys.states()]);
    // The router's own families (pairs by decision, frame jobs) are counted
    // where they happen; its figures stay on the heartbeat.
    svc.spawn_heartbeat(&[], move || {
        let mut v = f.figures();
        v.push(("state_bytes_received".into(), state_bytes.get() as f64));
        let r = r.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        v.push(("trusted_precision".into(), Agreement::rate(r.agreement.trusted)));
        v.push(("flipped_precision".into(), Agreement::rate(r.agreement.flipped)));
        v.push(("vle_label_accuracy".into(), Agreement::rate(r.agreement.vle)));
        for (name, n) in ["oracle", "vle", "vle_flipped", "uncertain"].iter().zip(r.last_round) {
            v.push((format!("round_{name}"), n as f64));
        }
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
    let timeout = Duration::from_secs_f64(cfg.feedback.label_timeout_s);
    let (oracle_key, truth_key) = (svc.keys.oracle_query(), svc.keys.oracle_truth());
    let scripted = cfg.oracle.backend == OracleKind::Scripted;
    svc.serve(&svc.keys.router_label(), |req: LabelRequest| {
        let (svc, routing, oracle_key, truth_key, log_path, cfg) = (&svc, &routing, &oracle_key, &truth_key, &log_path, &cfg);
        let (routed, round_pairs, rounds, agreement_gauge, failures, refused, rule) =
            (&routed, &round_pairs, &rounds, &agreement_gauge, &failures, &refused, &rule);
        async move {
            let planned = routing.lock().unwrap_or_else(std::sync::PoisonError::into_inner).plan(&req, rule);
            let plan = match planned {
                Ok(p) => p,
                Err(e) => {
                    refused.with_label_values(&["malformed"]).inc();
                    tracing::warn!(error = %e, request = req.request_id, "label request refused");
                    return Err(format!("refused: {e}"));
                }
            };
            let oracle_req = plan.oracle_request();
            let reply = if oracle_req.pairs.is_empty() {
                None
            } else {
                // A restarting gateway is waited for: a repeated request is
                // answered from its ledger and cache, never paid twice.
                match svc.client().ask_until_served::<_, OracleReply>(oracle_key, &oracle_req, timeout).await {
                    Ok(reply) => Some(reply),
                    Err(e) => {
                        failures.with_label_values(&["oracle"]).inc();
                        tracing::error!(error = %e, request = req.request_id, "oracle request failed");
                        return Err(format!("oracle: {e}"));
                    }
                }
            };
            let last = {
                let mut r = routing.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                if let Some(reply) = &reply {
                    if reply.exhausted && !r.budget.is_some_and(|b| b.exhausted) {
                        tracing::error!(used = reply.used, budget = reply.budget, "the oracle is exhausted: no more pairs go to it");
                    }
                    r.budget = Some(OracleState::of(reply));
                }
                r.budget.unwrap_or(OracleState { used: 0, budget: cfg.oracle.budget, exhausted: false })
            };
            let batch = plan.labels(reply.as_ref(), last);
            let fresh = routing.lock().unwrap_or_else(std::sync::PoisonError::into_inner).first_answer(req.request_id);
            if fresh {
                // The ground truth's labels, free of charge, for the log and
                // the agreement figures only.
                let truth = if scripted && plan.round.is_some() {
                    let tr = TruthRequest { pairs: plan.decisions.iter().map(|d| d.0).collect() };
                    svc.ask::<_, TruthReply>(truth_key, &tr, Duration::from_secs(10))
                        .await
                        .map_err(|e| tracing::warn!(error = %e, "no ground truth for the decision log"))
                        .ok()
                } else {
                    None
                };
                let records = plan.records(&batch, truth.as_ref());
                let mut r = routing.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                r.agreement.add(&records);
                for (name, value) in [("trusted", r.agreement.trusted), ("flipped", r.agreement.flipped), ("vle", r.agreement.vle)] {
                    agreement_gauge.with_label_values(&[name]).set(Agreement::rate(value));
                }
                let counts = [Decision::Oracle, Decision::Vle, Decision::VleFlipped, Decision::Uncertain].map(|d| plan.count(d) as u64);
                for (d, n) in [Decision::Oracle, Decision::Vle, Decision::VleFlipped, Decision::Uncertain].iter().zip(counts) {
                    routed.with_label_values(&[d.as_str()]).inc_by(n);
                    round_pairs.with_label_values(&[d.as_str()]).set(n as f64);
                }
                r.last_round = counts;
                rounds.with_label_values(&[if plan.round.is_some() { "filtered" } else { "oracle-only" }]).inc();
                let written = r.log.as_mut().map(|f| {
                    let mut text = String::new();
                    for rec in &records {
                        text.push_str(&serde_json::to_string(rec).expect("records serialise"));
                        text.push('\n');
                    }
                    f.write_all(text.as_bytes()).and_then(|_| f.flush())
                });
                if let Some(Err(e)) = written {
                    tracing::error!(error = %e, path = %log_path.display(), "cannot write the decision log");
                }
                tracing::info!(
                    request = req.request_id,
                    round = ?plan.round,
                    oracle = counts[0],
                    trusted = counts[1],
                    flipped = counts[2],
                    uncertain = counts[3],
                    "round routed"
                );
            }
            Ok(batch)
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

//! roved-oracle: the oracle gateway. Serves [`roved_proto::OracleRequest`]s
//! on its queryable with the configured oracle (the scripted teacher, or
//! Gemini on frames it renders from the actor's simulator states), within
//! the budget recorded in its ledger; reads ground-truth rewards from the
//! transition stream.

use anyhow::Context;
use clap::Parser;
use prometheus::IntCounterVec;
use roved_oracle::backend::Backend;
use roved_oracle::cache::AnswerCache;
use roved_oracle::frames::{FrameLimits, FrameStore};
use roved_oracle::gemini::oracle::{GeminiMetrics, GeminiOracle, Question};
use roved_oracle::gemini::{self, ApiKey, RetryPolicy};
use roved_oracle::human::desk::Desk;
use roved_oracle::human::web::{self, PageInfo};
use roved_oracle::human::{HumanOracle, SharedDesk};
use roved_oracle::limiter::Limiter;
use roved_oracle::render::Renderer;
use roved_oracle::{
    ledger::Ledger,
    outcome_label,
    store::{GtStore, StoreLimits},
    teacher::{ScriptedTeacher, TeacherParams},
    Gateway,
};
use roved_proto::{GtLogReply, Keys, OracleReply, OracleRequest, StateBatch, TransitionBatch, TruthRequest};
use roved_runtime::config::OracleKind;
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
    let mut gateway = Gateway::new(teacher, ledger, store, cfg.oracle.budget, cfg.reward.segment_len, scale);
    let mut page = None;
    match cfg.oracle.backend {
        OracleKind::Scripted => {}
        OracleKind::Gemini => {
            let (gemini, frames) = gemini(&svc)?;
            gateway = gateway.with_image_oracle(gemini, frames, 1);
        }
        OracleKind::Human => {
            let (human, frames, desk) = human(&svc)?;
            gateway = gateway.with_image_oracle(human, frames, cfg.human.frames);
            page = Some(desk);
        }
    }
    let gateway = Arc::new(Mutex::new(gateway));
    // The labelling page, once the gateway it reports on exists.
    let _page = match page {
        Some(desk) => Some(labelling_page(&svc, desk, gateway.clone()).await?),
        None => None,
    };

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

    // An image oracle's frames are rendered from the actor's states.
    let _states = if cfg.oracle.backend.needs_frames() {
        let (g, rejected, topic) = (gateway.clone(), svc.metrics.rejected.clone(), svc.keys.states());
        Some(
            svc.subscribe(topic.clone(), move |b: StateBatch| {
                if let Err(r) = lock(&g).observe_states(&b) {
                    rejected.reject(&topic, r.reason(), format_args!("state batch of actor {} ({} steps)", b.actor, b.frames.len()));
                }
            })
            .await?,
        )
    } else {
        None
    };

    let g = gateway.clone();
    let limit_wait = svc.metrics.counter("oracle_limit_wait_seconds_total", "Time queries waited for the rate and concurrency limits");
    let waited = limit_wait.clone();
    svc.spawn_heartbeat(roved_oracle::EXPORTS, move || {
        let mut figures = lock(&g).figures();
        figures.push(("limit_wait_s".into(), waited.get()));
        (figures, false)
    });

    let rate_log = svc.run_dir.join("oracle-rate.log");
    let (o, rate_path) = (&cfg.oracle, rate_log.display());
    let limiter =
        Limiter::persisted(o.requests_per_minute, o.tokens_per_minute, o.concurrency, &rate_log).with_context(|| format!("rate limits' record {rate_path}"))?;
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
        limiter: Arc::new(limiter),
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

/// The renderer and the state store of an image oracle, frames of `size`.
fn image_oracle(svc: &Service, size: usize) -> anyhow::Result<(Renderer, FrameStore)> {
    let cfg = &svc.config;
    let camera = roved_sim::Camera::square(&cfg.vle.camera, size);
    let renderer = Renderer::start(&cfg.env.task, camera, std::path::Path::new(&cfg.python.venv), &cfg.python.mujoco_gl)
        .with_context(|| format!("rendering frames of env.task = {:?}, vle.camera = {:?}", cfg.env.task, cfg.vle.camera))?;
    let limits = FrameLimits {
        actors: cfg.actor.count,
        horizon: cfg.run.total_env_steps,
        state_len: renderer.state_len,
        scene_len: renderer.scene_len,
        window: cfg.oracle.frame_window,
    };
    let states = svc.run_dir.join("oracle-states");
    let frames = FrameStore::open(&states, limits).with_context(|| format!("simulator states in {}", states.display()))?;
    Ok((renderer, frames))
}

/// The goal the oracle is shown: the task's sentence, or `vle.instruction`.
fn goal(cfg: &roved_runtime::config::RunConfig) -> anyhow::Result<String> {
    roved_vle::tasks::goal(&cfg.vle.instruction, &cfg.env.task)
        .with_context(|| format!("env.task = {:?} has no task sentence for the oracle; set vle.instruction", cfg.env.task))
}

/// The human backend, its state store and its desk.
fn human(svc: &Service) -> anyhow::Result<(Backend, FrameStore, SharedDesk)> {
    let h = &svc.config.human;
    let (renderer, frames) = image_oracle(svc, h.image_size)?;
    let desk: SharedDesk = Arc::new(Mutex::new(Desk::new(Duration::from_secs_f64(h.claim_s), Duration::from_secs_f64(h.undo_s))));
    Ok((Backend::Human(HumanOracle::new(desk.clone()), renderer), frames, desk))
}

/// Serves the labelling page on `human.listen` and prints its address.
async fn labelling_page(svc: &Service, desk: SharedDesk, gateway: Arc<Mutex<Gateway>>) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let cfg = &svc.config;
    let listener = tokio::net::TcpListener::bind(&cfg.human.listen).await.with_context(|| format!("human.listen = {:?}", cfg.human.listen))?;
    let token = roved_oracle::human::token(&|v| std::env::var(v).ok());
    let url = format!("http://{}/?token={token}", listener.local_addr()?);
    tracing::info!(%url, "labelling page");
    println!("labelling page: {url}");
    let info = PageInfo {
        token,
        goal: goal(cfg)?,
        progress: Box::new(move || {
            let g = lock(&gateway);
            (g.used(), g.budget())
        }),
    };
    Ok(tokio::spawn(web::serve(listener, desk, Arc::new(info))))
}

/// The Gemini backend and the state store its frames come from; stops at
/// start-up, naming the setting, without a key, a task sentence, Meta-World
/// or a writable cache.
fn gemini(svc: &Service) -> anyhow::Result<(Backend, FrameStore)> {
    let cfg = &svc.config;
    let key = ApiKey::from_env(&|v| std::env::var(v).ok()).map_err(anyhow::Error::msg)?;
    let goal = goal(cfg)?;
    let (renderer, frames) = image_oracle(svc, cfg.gemini.image_size)?;
    let cache_path = svc.run_dir.join(&cfg.oracle.cache);
    let cache = AnswerCache::open(&cache_path).with_context(|| format!("oracle.cache = {}", cache_path.display()))?;
    tracing::info!(model = cfg.gemini.model, cached = cache.len(), skipped_lines = cache.skipped, cache = %cache_path.display(), "Gemini is the oracle");
    let g = &cfg.gemini;
    let retry = RetryPolicy { attempts: g.attempts, ..RetryPolicy::default() };
    let client = gemini::Client::new(&g.endpoint, &g.model, key, Duration::from_secs_f64(g.timeout_s), retry);
    let question = Question { model: g.model.clone(), prompts: (&cfg.gemini).into(), goal };
    let oracle = GeminiOracle::new(client, question, cache, GeminiMetrics::register(&svc.metrics));
    Ok((Backend::Gemini(Box::new(oracle), renderer), frames))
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
                let t = std::time::Instant::now();
                let (outcome, limits) = backend.judge(&ask, &limiter).await;
                waited.inc_by(limits.as_secs_f64());
                latency.with_label_values(&[backend.label()]).observe((t.elapsed() - limits).as_secs_f64());
                (i, outcome)
            });
        }
        // Each answer is charged in the ledger the moment it comes; those
        // that come together (all of the scripted teacher's) in one append.
        let mut judged = vec![None; plan.asks.len()];
        let mut unwritten = None;
        while let Some(first) = calls.join_next().await {
            let mut done = Vec::new();
            for call in std::iter::once(first).chain(std::iter::from_fn(|| calls.try_join_next())) {
                match call {
                    Ok((i, outcome)) => done.push((i, outcome)),
                    Err(e) => tracing::error!(error = %e, "an oracle call failed; its pair is unavailable (not charged)"),
                }
            }
            let asks: Vec<_> = done.iter().map(|&(i, outcome)| (&plan.asks[i], outcome)).collect();
            match lock(&self.gateway).record(req.request_id, &asks) {
                Ok(recorded) => done.iter().zip(recorded).for_each(|(&(i, _), r)| judged[i] = Some(r)),
                Err(e) => unwritten = Some(e),
            }
        }
        let answered = lock(&self.gateway).commit(plan, judged);
        self.used_gauge.set(answered.reply.used as f64);
        if let Some(e) = unwritten {
            tracing::error!(error = %e, ledger = %self.ledger_path.display(), "cannot write the ledger; refusing the request");
            return Err(format!("ledger write failed: {e}"));
        }
        for o in answered.fresh {
            self.outcomes.with_label_values(&[backend.label(), outcome_label(o)]).inc();
        }
        for (pair, reason) in answered.dropped {
            self.rejected.reject(&self.query_key, reason, format_args!("pair {pair} of request {}", req.request_id));
        }
        Ok(answered.reply)
    }
}

/// The gateway, also after a panic elsewhere poisoned its lock: its ledger
/// is synced before every reply, so what it holds stays usable.
fn lock(g: &Mutex<Gateway>) -> std::sync::MutexGuard<'_, Gateway> {
    g.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

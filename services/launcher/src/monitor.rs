//! Following a run over Zenoh: the services' heartbeats, the actor's
//! evaluations as rows of `metrics.csv`, a progress line every few
//! seconds, and at the end `summary.json` and `success.png`.
//!
//! `roved train` follows the services it starts; `roved monitor` follows a
//! deployment's (containers that compose starts, whose labeller replicas
//! come and go). Both are this one [`Monitor`].

use crate::rundir::{read_metrics, MetricsCsv, Summary, VLE_FIGURES};
use anyhow::{bail, Context};
use roved_proto::{EvalResult, Heartbeat, Keys};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

/// How often [`Monitor::follow`] prints progress.
pub const TICK: Duration = Duration::from_secs(5);

pub struct Monitor {
    summary: Arc<Mutex<Summary>>,
    _heartbeats: Subscriber<()>,
    evals: Subscriber<FifoChannelHandler<Sample>>,
    csv: MetricsCsv,
    run_dir: PathBuf,
    total_env_steps: u64,
    /// The run's wall clock: the seconds before this process (a resumed
    /// run's) and since it started following.
    wall_before: f64,
    started: Instant,
    last_eval: Option<EvalResult>,
    last_steps: (f64, Instant),
}

impl Monitor {
    /// Subscribes to the run of `keys` on `session`. `metrics.csv` in
    /// `run_dir` is continued when `resume` and it exists, else started
    /// afresh; the wall clock goes on from the run's last `summary.json`.
    pub async fn open(session: &zenoh::Session, keys: &Keys, summary: Summary, run_dir: &Path, resume: bool, total_env_steps: u64) -> anyhow::Result<Monitor> {
        let wall_before = std::fs::read_to_string(run_dir.join("summary.json"))
            .ok()
            .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
            .and_then(|v| v["wall_s"].as_f64())
            .filter(|_| resume)
            .unwrap_or(0.0);
        let summary = Arc::new(Mutex::new(summary));
        let s = summary.clone();
        let heartbeats = session
            .declare_subscriber(keys.status_all())
            .callback(move |sample| {
                if let Ok(hb) = roved_proto::decode::<Heartbeat>(&sample.payload().to_bytes()) {
                    lock(&s).observe(hb);
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to heartbeats: {e}"))?;
        let evals = session.declare_subscriber(keys.eval()).await.map_err(|e| anyhow::anyhow!("subscribing to evaluations: {e}"))?;
        let path = run_dir.join("metrics.csv");
        let csv = if resume && path.exists() { MetricsCsv::append(&path) } else { MetricsCsv::create(&path) }.with_context(|| path.display().to_string())?;
        Ok(Monitor {
            summary,
            _heartbeats: heartbeats,
            evals,
            csv,
            run_dir: run_dir.to_path_buf(),
            total_env_steps,
            wall_before,
            started: Instant::now(),
            last_eval: None,
            last_steps: (0.0, Instant::now()),
        })
    }

    /// Waits for the next evaluation and writes its row; false once the
    /// subscription has closed. An undecodable sample is skipped.
    async fn next_eval(&mut self) -> anyhow::Result<bool> {
        let Ok(s) = self.evals.recv_async().await else { return Ok(false) };
        self.record(&s)?;
        Ok(true)
    }

    /// Follows the run until `on_tick` says it is over (true), the
    /// evaluations' subscription closes, or SIGINT/SIGTERM: each
    /// evaluation is written as it arrives, and every [`TICK`] the progress
    /// line is printed and `on_tick` called. Returns whether a signal ended
    /// it.
    pub async fn follow(&mut self, mut on_tick: impl FnMut(&Monitor) -> anyhow::Result<bool>) -> anyhow::Result<bool> {
        let shutdown = roved_runtime::Shutdown::new();
        shutdown.on_signals();
        let mut tick = tokio::time::interval(TICK);
        loop {
            tokio::select! {
                open = self.next_eval() => {
                    if !open? {
                        return Ok(false);
                    }
                }
                _ = tick.tick() => {
                    println!("{}", self.tick());
                    if on_tick(self)? {
                        return Ok(false);
                    }
                }
                _ = shutdown.wait() => return Ok(true),
            }
        }
    }

    /// Writes the evaluations that arrived but were not read yet.
    pub fn drain_evals(&mut self) -> anyhow::Result<()> {
        while let Ok(Some(s)) = self.evals.try_recv() {
            self.record(&s)?;
        }
        Ok(())
    }

    fn record(&mut self, s: &Sample) -> anyhow::Result<()> {
        let Ok(e) = roved_proto::decode::<EvalResult>(&s.payload().to_bytes()) else { return Ok(()) };
        let sm = lock(&self.summary);
        let used = sm.figure("oracle", "oracle_used").unwrap_or(0.0) as u64;
        let vle: Vec<Option<f64>> = VLE_FIGURES.iter().map(|(svc, f)| sm.figure(svc, f)).collect();
        drop(sm);
        self.csv.row(&e, used, self.wall_s(), &vle)?;
        self.last_eval = Some(e);
        Ok(())
    }

    /// The progress line since the last tick: steps, updates, the latest
    /// evaluation, oracle labels and env steps per second.
    fn tick(&mut self) -> String {
        let sm = lock(&self.summary);
        let steps = sm.figure("actor", "env_steps").unwrap_or(0.0);
        let rate = (steps - self.last_steps.0) / self.last_steps.1.elapsed().as_secs_f64().max(1e-9);
        self.last_steps = (steps, Instant::now());
        let eval = self.last_eval.as_ref().map(|e| format!("{:.2} @{}", e.success_rate, e.env_steps)).unwrap_or_else(|| "-".into());
        let oracle = match (sm.figure("oracle", "oracle_used"), sm.figure("oracle", "oracle_budget")) {
            (Some(u), Some(b)) => format!("{u}/{b}"),
            _ => "-".into(),
        };
        format!(
            "[{:>6.0}s] steps {}/{} | updates {} | eval success {} | oracle labels {} | {:.0} steps/s",
            self.wall_s(),
            steps,
            self.total_env_steps,
            sm.figure("learner", "updates").unwrap_or(0.0),
            eval,
            oracle,
            rate
        )
    }

    /// The latest heartbeats.
    pub fn summary(&self) -> MutexGuard<'_, Summary> {
        lock(&self.summary)
    }

    pub fn wall_s(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }

    /// Writes `summary.json` with the services' exit codes and restarts
    /// (empty where the monitor started none).
    pub fn write_summary(&self, exits: &BTreeMap<String, Option<i32>>, restarts: &BTreeMap<String, u32>) -> anyhow::Result<()> {
        let json = lock(&self.summary).to_json(self.wall_s(), exits, restarts);
        let path = self.run_dir.join("summary.json");
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&json)?)?;
        std::fs::rename(&tmp, &path).with_context(|| path.display().to_string())
    }

    /// Draws `success.png` of the run with the venv's matplotlib; says why
    /// not on stderr.
    pub fn plot(&self, venv: &Path, name: &str) {
        let png = self.run_dir.join("success.png");
        match plot(venv, &png, &[(name.to_string(), self.run_dir.join("metrics.csv"))]) {
            Ok(()) => println!("plot: {}", png.display()),
            Err(e) => eprintln!("no plot: {e:#}"),
        }
    }
}

/// Plots with the venv's matplotlib (the script ships in the binary).
pub fn plot(venv: &Path, out: &Path, runs: &[(String, PathBuf)]) -> anyhow::Result<()> {
    for (_, csv) in runs {
        read_metrics(csv).map_err(anyhow::Error::msg)?;
    }
    let script = std::env::temp_dir().join(format!("roved-plot-{}.py", std::process::id()));
    std::fs::write(&script, include_str!("../python/plot_success.py"))?;
    let python = venv.join("bin/python");
    let status = std::process::Command::new(&python)
        .arg(&script)
        .arg(out)
        .args(runs.iter().map(|(l, p)| format!("{l}={}", p.display())))
        .status()
        .with_context(|| format!("running {} (make the venv with deploy/setup.sh)", python.display()))?;
    let _ = std::fs::remove_file(&script);
    if !status.success() {
        bail!("plotting failed ({status})");
    }
    Ok(())
}

fn lock(summary: &Mutex<Summary>) -> MutexGuard<'_, Summary> {
    summary.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

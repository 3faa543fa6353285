//! `roved`: the embedded default. `roved train` starts the run's services
//! as separate processes on loopback, shows progress and writes
//! `runs/<name>/`; `roved report` plots runs together.

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use roved_launcher::monitor::{plot, Monitor};
use roved_launcher::plan::{loopback, Proc};
use roved_launcher::rundir::{read_metrics, Summary};
use roved_proto::Keys;
use roved_runtime::access::Role;
use roved_runtime::config::RunConfig;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};
use tokio::process::{Child, Command};

#[derive(Parser)]
#[command(name = "roved", about = "ROVED / PEBBLE preference-based RL on Meta-World, as five Zenoh services")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train: start every service of the run on loopback and follow it.
    Train {
        /// Run config (TOML); defaults are the paper's (deploy/roved.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override a config field, e.g. `--set sac.batch_size=256`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Run name (shorthand for --set run.name=NAME).
        #[arg(long)]
        name: Option<String>,
        /// Delete an existing run directory of the same name first.
        #[arg(long, conflicts_with = "resume")]
        fresh: bool,
        /// Continue the run of this name from its latest checkpoint (its
        /// saved config.toml, plus any --set, e.g. more run.total_env_steps).
        #[arg(long)]
        resume: bool,
        /// Where the service binaries are (default: next to this one).
        #[arg(long)]
        bin_dir: Option<PathBuf>,
    },
    /// The project's own VLE: `roved vle pretrain | report | throughput`
    /// (runs `roved-vle`, next to this binary; `roved vle --help` lists them).
    #[command(disable_help_flag = true)]
    Vle {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Print the config of a zenohd router that admits only the run's
    /// services (user/password from the users file) and gives each only
    /// the keys it owns (access control); services then run with
    /// `--zenoh-mode client --connect <router> --zenoh-auth true`.
    ZenohdConfig {
        /// The run id (the key prefix roved/<run>/).
        #[arg(long)]
        run: String,
        /// The `user:password` file (users named after the services).
        #[arg(long)]
        users_file: PathBuf,
        /// The users file's path as zenohd sees it (default: --users-file).
        #[arg(long)]
        users_path: Option<String>,
        /// Endpoints zenohd listens on.
        #[arg(long, default_value = "tcp/0.0.0.0:7447", value_delimiter = ',')]
        listen: Vec<String>,
    },
    /// Follow a run whose services were started elsewhere (a `docker
    /// compose` deployment): print its progress, write its metrics.csv,
    /// summary.json and success.png into the run directory. Ends when the
    /// learner has finished, or on SIGINT/SIGTERM.
    Monitor {
        #[command(flatten)]
        service: roved_runtime::args::ServiceArgs,
        /// The most labeller replicas followed at once.
        #[arg(long, default_value_t = 64)]
        max_replicas: usize,
    },
    /// Plot eval success of one or more runs into one PNG.
    Report {
        /// Run directories (each with a metrics.csv).
        runs: Vec<PathBuf>,
        #[arg(long, default_value = "success.png")]
        out: PathBuf,
        /// The venv with matplotlib.
        #[arg(long, default_value = ".venv")]
        venv: PathBuf,
        /// Success rate the table reports the first crossing of.
        #[arg(long, default_value_t = 0.8)]
        threshold: f64,
    },
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    roved_runtime::service::init_tracing(roved_runtime::args::LogFormat::Human);
    match Cli::parse().cmd {
        Cmd::Train { config, mut overrides, name, fresh, resume, bin_dir } => {
            if let Some(n) = name {
                overrides.push(format!("run.name={n:?}"));
            }
            let mut cfg = RunConfig::load(config.as_deref(), &overrides)?;
            if resume {
                let saved = cfg.run_dir().join("config.toml");
                cfg = RunConfig::load(Some(&saved), &overrides).context("--resume reads the run's own config.toml")?;
            }
            let mode = if resume {
                Mode::Resume
            } else if fresh {
                Mode::Fresh
            } else {
                Mode::New
            };
            let bin_dir = match bin_dir {
                Some(d) => d,
                None => std::env::current_exe()?.parent().context("binary directory")?.to_path_buf(),
            };
            train(cfg, mode, &bin_dir).await
        }
        Cmd::Vle { args } => {
            let bin = std::env::current_exe()?.parent().context("binary directory")?.join("roved-vle");
            let status = std::process::Command::new(&bin)
                .args(&args)
                .status()
                .with_context(|| format!("running {} (build it: cargo build --release)", bin.display()))?;
            std::process::exit(status.code().unwrap_or(1));
        }
        Cmd::ZenohdConfig { run, users_file, users_path, listen } => {
            let users = roved_runtime::access::UsersFile::read(&users_file)?;
            let keys = Keys::new(&run)?;
            let path = users_path.unwrap_or_else(|| users_file.display().to_string());
            println!("{}", serde_json::to_string_pretty(&roved_runtime::access::zenohd_config(&keys, &users, &path, &listen))?);
            Ok(())
        }
        Cmd::Monitor { service, max_replicas } => follow(&service, max_replicas).await,
        Cmd::Report { runs, out, venv, threshold } => {
            let labelled: Vec<(String, PathBuf)> =
                runs.iter().map(|r| (r.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), r.join("metrics.csv"))).collect();
            println!("{}", roved_launcher::rundir::REPORT_HEADER);
            for (name, csv) in &labelled {
                let rows = read_metrics(csv).map_err(anyhow::Error::msg)?;
                println!("{}", roved_launcher::rundir::report_line(name, &rows, threshold));
            }
            plot(&venv, &out, &labelled)?;
            println!("plot: {}", out.display());
            Ok(())
        }
    }
}

/// `roved monitor`: follows a deployed run until its learner finishes.
async fn follow(args: &roved_runtime::args::ServiceArgs, max_replicas: usize) -> anyhow::Result<()> {
    let cfg = args.load_config()?;
    let run_dir = args.run_dir(&cfg);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("run directory {}", run_dir.display()))?;
    let keys = Keys::new(&cfg.run.name)?;
    let zconf = roved_runtime::args::session_config(&cfg, Role::Monitor.name(), &roved_runtime::args::process_env)?;
    let session = zenoh::open(zconf).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let singletons: Vec<&str> = roved_launcher::plan::services(&cfg).into_iter().map(|(s, _)| s).filter(|s| *s != "labeller").collect();
    let resume = run_dir.join("metrics.csv").exists();
    let summary = Summary::deployment(&singletons, max_replicas);
    let mut mon = Monitor::open(&session, &keys, summary, &run_dir, resume, cfg.run.total_env_steps).await?;
    println!(
        "following run {} ({:?} on {}; {}); writing {}",
        cfg.run.name,
        cfg.run.method,
        cfg.env.task,
        if resume { "resumed" } else { "new" },
        run_dir.display()
    );
    let none = (BTreeMap::new(), BTreeMap::new());
    // The run is over once the learner has finished and the actor has
    // published its final evaluation (which can come after the learner's
    // end); an actor that never says so is waited for ACTOR_GRACE.
    let mut learner_done: Option<Instant> = None;
    let interrupted = mon
        .follow(|mon| {
            mon.write_summary(&none.0, &none.1)?;
            let sm = mon.summary();
            if learner_done.is_none() && sm.finished("learner") {
                println!("the learner has finished");
                learner_done = Some(Instant::now());
            }
            let Some(since) = learner_done else { return Ok(false) };
            if sm.finished("actor") {
                return Ok(true);
            }
            if since.elapsed() > ACTOR_GRACE {
                println!("the actor has not said it finished within {} s of the learner; ending without its final evaluation", ACTOR_GRACE.as_secs());
                return Ok(true);
            }
            Ok(false)
        })
        .await?;
    if interrupted {
        println!("interrupted");
    }
    mon.drain_evals()?;
    mon.write_summary(&none.0, &none.1)?;
    mon.plot(Path::new(&cfg.python.venv), &cfg.run.name);
    drop(mon);
    let _ = session.close().await;
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    New,
    Fresh,
    Resume,
}

struct Running {
    service: String,
    name: String,
    child: Child,
}

async fn train(mut cfg: RunConfig, mode: Mode, bin_dir: &Path) -> anyhow::Result<()> {
    let run_dir = cfg.run_dir();
    match mode {
        Mode::Resume if !run_dir.join("checkpoints/latest/state.json").exists() => {
            bail!("{} has no checkpoints/latest to resume from", run_dir.display())
        }
        Mode::Resume => {}
        Mode::Fresh if run_dir.exists() => std::fs::remove_dir_all(&run_dir)?,
        Mode::New if run_dir.exists() => {
            bail!("{} already exists: pick another --name, --resume it, or pass --fresh to delete it", run_dir.display())
        }
        _ => {}
    }
    std::fs::create_dir_all(run_dir.join("logs"))?;
    // Absolute paths, so that services can run from anywhere.
    cfg.python.venv = std::fs::canonicalize(&cfg.python.venv)
        .with_context(|| format!("python.venv {:?} does not exist: run deploy/setup.sh", cfg.python.venv))?
        .display()
        .to_string();
    roved_launcher::preflight::check_task(&Path::new(&cfg.python.venv).join("bin/python"), &cfg.env.task).map_err(anyhow::Error::msg)?;
    roved_launcher::preflight::check_oracle_key(&cfg, &|v| std::env::var(v).ok()).map_err(anyhow::Error::msg)?;
    if cfg.renders_frames() {
        cfg.vle.weights = std::fs::canonicalize(&cfg.vle.weights)
            .with_context(|| format!("vle.weights {:?} does not exist: the own VLE's weights ship in services/vle/weights/ (run from the repository root, or `roved vle pretrain`); CLIP/LIV weights are converted with services/vle/convert_checkpoint.py", cfg.vle.weights))?
            .display()
            .to_string();
    }
    // The loopback mesh names every link, one opener per pair.
    cfg.zenoh.gossip = false;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml())?;
    let keys = Keys::new(&cfg.run.name)?;
    let procs = loopback(&cfg);
    let (services, monitor) = procs.split_at(procs.len() - 1);

    // The launcher's own session: eval results and heartbeats.
    let mut own = cfg.clone();
    own.zenoh.listen = vec![monitor[0].listen.clone()];
    own.zenoh.connect = monitor[0].connect.clone();
    let zconf = roved_runtime::args::session_config(&own, Role::Monitor.name(), &roved_runtime::args::process_env)?;
    let session = zenoh::open(zconf).await.map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    let summary = Summary::new(services.iter().map(|p| (p.name.clone(), p.service.clone())));
    let mut mon = Monitor::open(&session, &keys, summary, &run_dir, mode == Mode::Resume, cfg.run.total_env_steps).await?;

    let mut running = Vec::new();
    for p in services {
        running.push(spawn(bin_dir, p, &config_path, &run_dir, mode == Mode::Resume, &cfg)?);
    }
    println!("run {} ({:?} on {}): {} services started; logs in {}", cfg.run.name, cfg.run.method, cfg.env.task, running.len(), run_dir.join("logs").display());

    let mut failure = None;
    // Services that exited with code 0, and when.
    let mut left: Vec<(String, Instant)> = Vec::new();
    let mut noticed: Vec<String> = Vec::new();
    let mut exits = BTreeMap::new();
    // Restarts made, and those waiting for their backoff.
    let mut restarts: BTreeMap<String, u32> = BTreeMap::new();
    let mut due: Vec<(String, Instant)> = Vec::new();
    let interrupted = mon
        .follow(|mon| {
            let sm = mon.summary();
            let steps = sm.figure("actor", "env_steps").unwrap_or(0.0);
            let done = sm.finished("learner");
            let all_sent = sm.figure("learner", "received").unwrap_or(0.0).max(steps) >= cfg.run.total_env_steps as f64;
            drop(sm);
            for died in reap(&mut running, &mut exits, &mut left, &run_dir.join("logs")) {
                match plan_restart(&died, &cfg, &run_dir, &mut restarts) {
                    Ok(wait) => {
                        println!(
                            "service {} exited with {}; starting it again in {} s (restart {} of {}); the end of its log:\n  {}",
                            died.name,
                            died.status,
                            wait.as_secs(),
                            restarts[&died.name],
                            cfg.run.max_restarts,
                            died.last_lines.join("\n  ")
                        );
                        due.push((died.name.clone(), Instant::now() + wait));
                        if died.name == "learner" {
                            // The resumed learner starts at its checkpoint:
                            // a new actor goes on from there.
                            if let Some(i) = running.iter().position(|r| r.name == "actor") {
                                let mut actor = running.remove(i);
                                let _ = actor.child.start_kill();
                                due.push(("actor".into(), Instant::now() + wait));
                            }
                        }
                    }
                    Err(msg) => failure = Some(msg),
                }
            }
            if failure.is_some() {
                return Ok(true);
            }
            let (now, mut started_again) = (Instant::now(), Vec::new());
            due.retain(|(name, at)| {
                let ready = *at <= now;
                if ready {
                    started_again.push(name.clone());
                }
                !ready
            });
            for name in started_again {
                let p = services.iter().find(|p| p.name == name).expect("a service of this run");
                running.push(spawn(bin_dir, p, &config_path, &run_dir, name == "learner", &cfg)?);
                left.retain(|(n, _)| *n != name);
                noticed.retain(|n| *n != name);
            }
            // A service that exited 0 is done if the run is: the actor
            // once everything it sent is received, the others once the
            // learner has finished. Otherwise it left early, whatever
            // its exit code, noticed after a grace for the last
            // heartbeats.
            let needed = |service: &str| if service == "actor" { !all_sent && !done } else { !done };
            for (service, _) in &left {
                if needed(service) && !noticed.contains(service) {
                    println!("service {service} exited (code 0) before the run's end; see {}", run_dir.join(format!("logs/{service}.log")).display());
                    noticed.push(service.clone());
                }
            }
            let early = left.iter().find(|(service, since)| needed(service) && since.elapsed() > LEFT_GRACE);
            if let Some((service, _)) = early {
                failure = Some(format!(
                    "service {service} exited before the run's end (at step {steps} of {}); see {}",
                    cfg.run.total_env_steps,
                    run_dir.join(format!("logs/{service}.log")).display()
                ));
                return Ok(true);
            }
            if done && due.is_empty() && !running.iter().any(|r| r.name == "actor") {
                return Ok(true);
            }
            Ok(false)
        })
        .await?;
    if interrupted {
        println!("interrupted: stopping the services");
    }
    // Collect the final eval that may still be in flight.
    mon.drain_evals()?;
    tokio::time::sleep(Duration::from_millis(1500)).await; // last heartbeats
    let exits = stop_all(running, exits).await;
    mon.write_summary(&exits, &restarts)?;
    let wall = mon.wall_s();
    mon.plot(Path::new(&cfg.python.venv), &cfg.run.name);
    drop(mon);
    let _ = session.close().await;
    println!("run directory: {} ({wall:.0} s)", run_dir.display());
    if let Some(f) = failure {
        bail!(f);
    }
    Ok(())
}

fn spawn(bin_dir: &Path, p: &Proc, config: &Path, run_dir: &Path, resume: bool, cfg: &RunConfig) -> anyhow::Result<Running> {
    let bin = bin_dir.join(format!("roved-{}", p.service));
    let log = std::fs::OpenOptions::new().create(true).append(true).open(run_dir.join("logs").join(format!("{}.log", p.name)))?;
    let mut cmd = Command::new(&bin);
    if p.name == "learner" {
        if resume {
            cmd.arg("--resume");
        }
        if cfg.compute.threads > 0 {
            // candle's CPU kernels (engine `candle`) size themselves from it.
            cmd.env("RAYON_NUM_THREADS", cfg.compute.threads.to_string());
        }
    }
    if p.service == "labeller" {
        cmd.env("RAYON_NUM_THREADS", cfg.vle.threads.to_string());
    }
    // The first process opens no link.
    if !p.connect.is_empty() {
        cmd.arg("--connect").arg(p.connect.join(","));
    }
    let child = cmd
        .arg("--config")
        .arg(config)
        .arg("--run-dir")
        .arg(run_dir)
        .arg("--instance")
        .arg(&p.name)
        .arg("--listen")
        .arg(&p.listen)
        .arg("--metrics-addr")
        .arg(&p.metrics_addr)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .kill_on_drop(true)
        .spawn()
        .with_context(|| format!("starting {} (build it: cargo build --release)", bin.display()))?;
    Ok(Running { service: p.service.clone(), name: p.name.clone(), child })
}

/// How long a service that exited 0 may precede the run's end.
const LEFT_GRACE: Duration = Duration::from_secs(15);

/// How long `roved monitor` waits, after the learner has finished, for the
/// actor to say that its final evaluation is out.
const ACTOR_GRACE: Duration = Duration::from_secs(120);

/// A service that exited with a failure.
struct Died {
    name: String,
    status: std::process::ExitStatus,
    /// The last error lines of its log.
    last_lines: Vec<String>,
}

/// Removes services that exited, recording their exit codes, and those
/// that exited 0 in `left`; returns those that failed.
fn reap(running: &mut Vec<Running>, exits: &mut BTreeMap<String, Option<i32>>, left: &mut Vec<(String, Instant)>, logs: &Path) -> Vec<Died> {
    let mut died = Vec::new();
    running.retain_mut(|r| match r.child.try_wait() {
        Ok(Some(status)) => {
            exits.insert(r.name.clone(), status.code());
            if r.service == "labeller" {
                // Replicas may leave while a run goes on: the router gives
                // their work to the others.
                println!("labeller replica {} left ({status}); the run goes on", r.name);
            } else if status.success() {
                left.push((r.name.clone(), Instant::now()));
            } else {
                let log = std::fs::read_to_string(logs.join(format!("{}.log", r.name))).unwrap_or_default();
                died.push(Died { name: r.name.clone(), status, last_lines: roved_launcher::preflight::last_errors(&log, 5) });
            }
            false
        }
        _ => true,
    });
    died
}

/// Whether and after how long a service that died is started again:
/// `run.max_restarts` times at most, after 1, 2, 4, ... s; the learner only
/// from a checkpoint (it resumes). Otherwise the message that ends the run.
fn plan_restart(d: &Died, cfg: &RunConfig, run_dir: &Path, restarts: &mut BTreeMap<String, u32>) -> Result<Duration, String> {
    let log = run_dir.join("logs").join(format!("{}.log", d.name));
    let end = format!("the end of {}:\n  {}", log.display(), d.last_lines.join("\n  "));
    let n = restarts.entry(d.name.clone()).or_insert(0);
    if *n >= cfg.run.max_restarts {
        return Err(format!("service {} exited with {} after {} restarts (run.max_restarts); {end}", d.name, d.status, *n));
    }
    if d.name == "learner" && !run_dir.join("checkpoints/latest/state.json").exists() {
        return Err(format!(
            "service learner exited with {} before its first checkpoint, so it cannot resume (run.checkpoint_every = {}); {end}",
            d.status, cfg.run.checkpoint_every
        ));
    }
    *n += 1;
    Ok(Duration::from_secs(1 << (*n - 1).min(5)))
}

/// SIGTERM to every service, then wait up to 20 s each before SIGKILL.
async fn stop_all(running: Vec<Running>, mut exits: BTreeMap<String, Option<i32>>) -> BTreeMap<String, Option<i32>> {
    for r in &running {
        if let Some(pid) = r.child.id() {
            // SAFETY: sending a signal to our own child process.
            unsafe { libc::kill(pid as i32, libc::SIGTERM) };
        }
    }
    for mut r in running {
        let code = match tokio::time::timeout(Duration::from_secs(20), r.child.wait()).await {
            Ok(Ok(s)) => s.code(),
            _ => {
                let _ = r.child.kill().await;
                None
            }
        };
        exits.insert(r.name, code);
    }
    exits
}

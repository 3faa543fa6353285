//! `roved-adapt-refit`: a ROVED run's adapter training (paper Sec. IV-B)
//! redone on the run's final data with other settings. It loads the run's
//! last checkpoint, `<run>/checkpoints/latest` (written again when a run
//! ends: the oracle-labelled pairs and the replay buffer with its frame
//! embeddings), makes fresh adapters with the run's
//! `[adapt]` settings and any `--set adapt.*`, trains them for as many
//! rounds of `adapt.steps_per_round` steps as the run's adapters had (on
//! all of its oracle pairs from the first step), and writes them to
//! `<out>/checkpoints/final/`, where `roved-vle report --run <out>` scores
//! them next to the frozen VLE. It answers whether a run's adapted VLE is
//! held back by its adapter settings or by the pairs the oracle labelled.

use anyhow::Context;
use clap::Parser;
use roved_learner::Learner;
use roved_proto::{META_WORLD_ACTION_DIM, META_WORLD_OBS_DIM};
use roved_runtime::config::RunConfig;
use std::path::PathBuf;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(about = "Train fresh VLE adapters on a ROVED run's final oracle pairs and replay, with other [adapt] settings")]
struct Args {
    /// The ROVED run directory (its config.toml and checkpoints/latest).
    #[arg(long)]
    run: PathBuf,
    /// Where the adapters go (`<out>/checkpoints/final/adapters.*`).
    #[arg(long)]
    out: PathBuf,
    /// Override an `[adapt]` field of the run's config, e.g.
    /// `--set adapt.temperature=10`.
    #[arg(long = "set", value_name = "adapt.FIELD=VALUE")]
    sets: Vec<String>,
    /// Rounds of `adapt.steps_per_round` steps (default: as many as the
    /// run's adapters were trained).
    #[arg(long)]
    rounds: Option<u64>,
    /// Leave the oracle's "equal" answers (y = 0.5) out of the preference loss.
    #[arg(long)]
    without_ties: bool,
}

fn main() -> anyhow::Result<()> {
    roved_runtime::service::init_tracing(roved_runtime::args::LogFormat::Human);
    let args = Args::parse();
    if let Some(s) = args.sets.iter().find(|s| !s.starts_with("adapt.")) {
        anyhow::bail!("--set {s}: only adapt.* fields can change; the rest is the run's");
    }
    let file = args.run.join("config.toml");
    // The run's own config makes the learner, so that the checkpoint's
    // adapters (of the run's sizes) load; the `--set` changes apply only to
    // the fresh adapters of the refit.
    let run_cfg = RunConfig::load(Some(&file), &[]).with_context(|| format!("{}: the run's config", file.display()))?;
    anyhow::ensure!(run_cfg.run.method.trains_adapters(), "{}: run.method = {:?} trains no adapters", file.display(), run_cfg.run.method);
    let adapt = RunConfig::load(Some(&file), &args.sets)?.adapt;
    roved_nn::set_threads(run_cfg.compute.threads);

    let spec = roved_learner::backbone_spec(&run_cfg)
        .with_context(|| format!("{}: vle.backbone = {:?} is not one roved can load", file.display(), run_cfg.vle.backbone))?;
    let vle = roved_vle::load(&spec).with_context(|| format!("the run's VLE ({})", run_cfg.vle.weights))?;
    let sentence = roved_vle::tasks::goal(&run_cfg.vle.instruction, &run_cfg.env.task)
        .with_context(|| format!("env.task = {:?} has no task sentence; set vle.instruction", run_cfg.env.task))?;
    let text = vle.embed_sentences(&[sentence.as_str()])?;

    let mut learner = Learner::new(&run_cfg, META_WORLD_OBS_DIM, META_WORLD_ACTION_DIM)?;
    learner.expect_frame_embeddings(vle.embed_dim())?;
    learner.set_instruction(text, vle.name())?;
    let dir = args.run.join("checkpoints").join("latest");
    learner.load_checkpoint(&dir).with_context(|| format!("{}: the run's last checkpoint", dir.display()))?;
    let trained = learner.roved().counts().last_adapt.steps;
    let rounds = args.rounds.unwrap_or(trained / run_cfg.adapt.steps_per_round.max(1) as u64);

    let t = Instant::now();
    let (pairs, stats) = learner.refit_adapters(&adapt, rounds, args.without_ties)?;
    let out = args.out.join("checkpoints").join("final");
    learner.roved().adapters().context("no adapters after the refit")?.save(&out).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "{} at {} env steps: {pairs} oracle pairs{}, {rounds} rounds of {} steps ({} in the run) in {:.1} s; last step: preference loss {:.4}, inverse-dynamics loss {:.4}; adapters in {}",
        args.run.display(),
        learner.processed(),
        if args.without_ties { " (ties left out)" } else { "" },
        adapt.steps_per_round,
        trained,
        t.elapsed().as_secs_f64(),
        stats.pref_loss,
        stats.invdyn_loss,
        out.display()
    );
    Ok(())
}

//! `roved-vle` (also `roved vle ...`): the project's own VLE.
//!
//! - `pretrain`: renders expert, noisy and random rollouts of the 42
//!   non-evaluation Meta-World tasks and trains the VLE on them
//!   ([`roved_vle::pretrain`]); writes the weights the labeller loads.
//! - `report`: on the 8 evaluation tasks, Spearman of VLE reward with time
//!   along expert trajectories, agreement of VLE labels (Eq. 4) with the
//!   scripted oracle, and Fig. 8-style plots.
//! - `probe`: how well the adapters G_L, G_I alone (Bradley-Terry on the
//!   VLE returns, Eq. 1-2 and 5) learn a task's ranking from K labelled
//!   pairs of one seed's report rollouts, measured on other seeds' pairs.
//! - `throughput`: frames rendered and embedded per second, 1 or more
//!   replica processes at once.
//!
//! Collection runs one task per child process (one rendering env per
//! process: a second one would render black), `--jobs` at a time, and is resumable.

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::{Parser, Subcommand};
use rand::SeedableRng;
use roved_labeller::report::{label_agreement, segment_pairs, spearman};
use roved_labeller::rollouts::{rollouts, Behaviour, Episode};
use roved_labeller::{episodes, Worker};
use roved_proto::{Doubles, FrameJob, FrameState};
use roved_runtime::config::VleSection;
use roved_sim::{init_python, Camera, Env, MetaWorld};
use roved_vle::adapters::Adapters;
use roved_vle::minilm::SentenceEncoder;
use roved_vle::pretrain::{pretrain, Kind, PretrainConfig, TrainEpisode};
use roved_vle::tasks::{pretraining_tasks, sentence, validation_tasks, EVAL_TASKS, SENTENCES};
use roved_vle::{Backbone, BackboneSpec};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "roved-vle", about = "roved's own VLE: pretraining, report, throughput")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Plan {
    /// Pretraining: 2 expert, noisy 0.3, noisy 1.0, random; a frame every 5 steps.
    Train,

    /// Report: 5 distinct expert, 2 noisy 0.5, 2 random; every step.
    Report,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum TaskSet {
    Eval,
    Validation,
}

/// The venv, the VLE's weights and where report rollouts are kept
/// (`report` and `probe`).
#[derive(clap::Args)]
struct RolloutFiles {
    #[arg(long, default_value = ".venv")]
    venv: PathBuf,
    #[arg(long, default_value = "services/vle/weights/roved-vle.safetensors")]
    weights: PathBuf,
    #[arg(long, default_value = "runs/vle-report-data")]
    data: PathBuf,
    /// Share of faces kept in the arm's meshes when the rollouts' frames
    /// are drawn (`vle.mesh_detail`; 1: as they are). Rollouts of another
    /// detail than 1 are kept in their own folders.
    #[arg(long, default_value_t = VleSection::default().mesh_detail)]
    mesh_detail: f64,
}

#[derive(Subcommand)]
enum Cmd {
    /// Collect the rollouts of one task (run by `pretrain` and `report`).
    Collect {
        #[arg(long)]
        task: String,
        #[arg(long)]
        dir: PathBuf,
        #[arg(long, value_enum)]
        plan: Plan,
        #[arg(long, default_value = ".venv")]
        venv: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 1.0)]
        mesh_detail: f64,
    },
    /// Collect pretraining rollouts (resumable) and train the VLE.
    Pretrain {
        #[arg(long, default_value = ".venv")]
        venv: PathBuf,
        /// Where rollouts are kept between runs.
        #[arg(long, default_value = "runs/vle-pretrain-data")]
        data: PathBuf,
        #[arg(long, default_value = "services/vle/weights/roved-vle.safetensors")]
        out: PathBuf,
        #[arg(long, default_value_t = 1500)]
        steps: usize,
        /// Collection processes at once.
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Leave the validation tasks out (to choose settings with `report --tasks validation`).
        #[arg(long)]
        hold_out_validation: bool,
    },
    /// Measure the VLE on the evaluation tasks.
    Report {
        #[command(flatten)]
        files: RolloutFiles,
        #[arg(long, default_value = "docs/vle-report")]
        out: PathBuf,
        /// Segment pairs per task.
        #[arg(long, default_value_t = 1000)]
        pairs: usize,
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// Seeds of the rollouts (each its own data in `<data>/seed-<s>`);
        /// the report gives the mean and spread over them.
        #[arg(long, value_delimiter = ',', default_value = "7,8,9")]
        seeds: Vec<u64>,
        /// Which tasks: the 8 evaluation tasks, or the 8 held-out validation tasks.
        #[arg(long, value_enum, default_value = "eval")]
        tasks: TaskSet,
        /// Only these tasks (repeatable; default: the whole `--tasks` set).
        #[arg(long = "task")]
        only: Vec<String>,
        /// A ROVED run directory: its adapted VLE (`checkpoints/final/adapters.*`)
        /// is reported next to the frozen one.
        #[arg(long)]
        run: Option<PathBuf>,
    },
    /// Train fresh adapters (preference loss only) on `labels` oracle-labelled
    /// segment pairs of the report rollouts of `train-seed`; print the label
    /// accuracy on the pairs of `eval-seeds` as training goes.
    Probe {
        #[command(flatten)]
        files: RolloutFiles,
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 6)]
        train_seed: u64,
        #[arg(long, value_delimiter = ',', default_value = "7,8,9")]
        eval_seeds: Vec<u64>,
        /// Labelled pairs to train on (ties left out).
        #[arg(long, default_value_t = 250)]
        labels: usize,
        /// Adapter steps in all; accuracy is printed 5 times on the way.
        #[arg(long, default_value_t = 1000)]
        steps: usize,
        #[arg(long, default_value_t = 32)]
        pair_batch: usize,
        #[arg(long, default_value_t = 1.0)]
        temperature: f64,
        #[arg(long, default_value_t = 3e-4)]
        lr: f64,
        #[arg(long, default_value_t = 1000)]
        pairs: usize,
        /// Residual adapters, started at the frozen VLE (`adapt.residual`).
        #[arg(long)]
        residual: bool,
    },
    /// Frames rendered and embedded per second by `replicas` processes at once.
    Throughput {
        #[arg(long, default_value = ".venv")]
        venv: PathBuf,
        #[arg(long, default_value = "roved")]
        backbone: String,
        /// Weights (roved); CLIP backbones run with random weights of the
        /// paper's size (speed does not depend on the values).
        #[arg(long, default_value = "services/vle/weights/roved-vle.safetensors")]
        weights: PathBuf,
        #[arg(long, default_value_t = 200)]
        frames: usize,
        #[arg(long, default_value_t = 1)]
        replicas: usize,
        /// Share of faces kept in the arm's meshes (`vle.mesh_detail`).
        #[arg(long, default_value_t = VleSection::default().mesh_detail)]
        mesh_detail: f64,
        /// Run as one replica and print its frames/s (used by the parent).
        #[arg(long, hide = true)]
        worker: bool,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().cmd {
        Cmd::Collect { task, dir, plan, venv, seed, mesh_detail } => collect(&task, &dir, plan, &venv, seed, mesh_detail),
        Cmd::Pretrain { venv, data, out, steps, jobs, seed, hold_out_validation } => {
            let cfg = PretrainConfig { steps, seed, ..Default::default() };
            run_pretrain(&venv, &data, &out, &cfg, jobs, hold_out_validation)
        }
        Cmd::Report { files: RolloutFiles { venv, weights, data, mesh_detail }, out, pairs, jobs, seeds, tasks, only, run } => {
            let mut list = match tasks {
                TaskSet::Eval => EVAL_TASKS.to_vec(),
                TaskSet::Validation => validation_tasks(),
            };
            if !only.is_empty() {
                list.retain(|t| only.iter().any(|o| o == t));
                anyhow::ensure!(
                    list.len() == only.len(),
                    "--task {only:?}: each must be one of {:?}",
                    match tasks {
                        TaskSet::Eval => EVAL_TASKS.to_vec(),
                        TaskSet::Validation => validation_tasks(),
                    }
                );
            }
            let a = ReportArgs { venv: &venv, weights: &weights, data: &data, mesh_detail, out: &out, pairs, jobs, run: run.as_deref() };
            run_report(&a, &list, &seeds)
        }
        Cmd::Probe {
            files: RolloutFiles { venv, weights, data, mesh_detail },
            task,
            train_seed,
            eval_seeds,
            labels,
            steps,
            pair_batch,
            temperature,
            lr,
            pairs,
            residual,
        } => {
            let params = roved_vle::adapters::AdapterParams { lr, temperature, ..Default::default() };
            probe(
                &ProbeArgs {
                    venv: &venv,
                    weights: &weights,
                    data: &data,
                    mesh_detail,
                    task: &task,
                    train_seed,
                    eval_seeds: &eval_seeds,
                    labels,
                    steps,
                    pair_batch,
                    pairs,
                    residual,
                },
                &params,
            )
        }
        Cmd::Throughput { venv, backbone, weights, frames, replicas, mesh_detail, worker } => {
            if worker {
                throughput_worker(&venv, &backbone, &weights, frames, mesh_detail)
            } else {
                throughput(&venv, &backbone, &weights, frames, replicas, mesh_detail)
            }
        }
    }
}

/// The frame camera of the VLE: corner, 64 px (the own VLE's input).
fn camera(mesh_detail: f64) -> Camera {
    Camera { mesh_detail, ..Camera::square("corner", roved_vle::own::IMAGE_SIZE) }
}

fn collect(task: &str, dir: &Path, plan: Plan, venv: &Path, seed: u64, mesh_detail: f64) -> anyhow::Result<()> {
    init_python(venv, "egl")?;
    let mut env = MetaWorld::with_camera(task, seed, false, &camera(mesh_detail)).with_context(|| format!("task {task}"))?;
    let (runs, every): (&[(Behaviour, usize)], u32) = match plan {
        Plan::Train => (&[(Behaviour::Expert, 2), (Behaviour::Noisy(0.3), 1), (Behaviour::Noisy(1.0), 1), (Behaviour::Random, 1)], 5),
        Plan::Report => (&[(Behaviour::Expert, 5), (Behaviour::Noisy(0.5), 2), (Behaviour::Random, 2)], 1),
    };
    let mut all = Vec::new();
    for (i, &(b, n)) in runs.iter().enumerate() {
        if b == Behaviour::Expert && plan == Plan::Report {
            // The scripted expert is deterministic: two episodes with the
            // same goal are the same episode, so keep only distinct ones.
            let mut kept: Vec<Episode> = Vec::new();
            for k in 0..8 * n as u64 {
                if kept.len() == n {
                    break;
                }
                let e = rollouts(&mut env, task, b, 1, 500, every, seed * 1000 + 100 * i as u64 + k)?.remove(0);
                if !kept.iter().any(|o| o.gt_rewards == e.gt_rewards) {
                    kept.push(e);
                }
            }
            all.extend(kept);
        } else {
            all.extend(rollouts(&mut env, task, b, n, 500, every, seed * 1000 + i as u64)?);
        }
    }
    episodes::save(dir, task, &all)?;
    Ok(())
}

/// The report rollouts of `task` at `seed`, collected unless they are
/// there already: the folder they are in.
fn report_rollouts(venv: &Path, data: &Path, task: &str, jobs: usize, seed: u64, mesh_detail: f64) -> anyhow::Result<PathBuf> {
    let dir = if mesh_detail == 1.0 { data.join(format!("seed-{seed}")) } else { data.join(format!("seed-{seed}-detail-{mesh_detail}")) };
    collect_all(venv, &dir, &[task], "report", jobs, seed, mesh_detail)?;
    Ok(dir)
}

/// Collects `tasks` not yet in `dir`, `jobs` child processes at a time.
fn collect_all(venv: &Path, dir: &Path, tasks: &[&str], plan: &str, jobs: usize, seed: u64, mesh_detail: f64) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let todo: Vec<&str> = tasks.iter().copied().filter(|t| !episodes::exists(dir, t)).collect();
    println!("collecting {} of {} tasks into {} ({jobs} at a time)", todo.len(), tasks.len(), dir.display());
    let started = Instant::now();
    for chunk in todo.chunks(jobs.max(1)) {
        let children: Vec<_> = chunk
            .iter()
            .map(|t| {
                std::process::Command::new(&exe)
                    .args(["collect", "--task", t, "--plan", plan, "--seed", &seed.to_string(), "--mesh-detail", &mesh_detail.to_string(), "--dir"])
                    .arg(dir)
                    .arg("--venv")
                    .arg(venv)
                    .stderr(std::process::Stdio::piped())
                    .spawn()
                    .map(|c| (t, c))
            })
            .collect::<Result<_, _>>()?;
        for (t, c) in children {
            let out = c.wait_with_output()?;
            if !out.status.success() {
                bail!("collecting {t} failed: {}", String::from_utf8_lossy(&out.stderr));
            }
            println!("  {t} done ({:.0} s)", started.elapsed().as_secs_f64());
        }
    }
    Ok(())
}

fn sentences_features(venv: &Path) -> anyhow::Result<Tensor> {
    let enc = SentenceEncoder::load(&SentenceEncoder::find_in_venv(venv)?, &Device::Cpu)?;
    let s: Vec<&str> = SENTENCES.iter().map(|(_, s)| *s).collect();
    Ok(enc.embed(&s)?)
}

fn task_index(task: &str) -> usize {
    SENTENCES.iter().position(|(t, _)| *t == task).expect("a Meta-World task")
}

fn run_pretrain(venv: &Path, data: &Path, out: &Path, cfg: &PretrainConfig, jobs: usize, hold_out_validation: bool) -> anyhow::Result<()> {
    let steps = cfg.steps;
    let mut tasks = pretraining_tasks();
    if hold_out_validation {
        let val = validation_tasks();
        tasks.retain(|t| !val.contains(t));
    }
    collect_all(venv, data, &tasks, "train", jobs, cfg.seed, 1.0)?;
    let mut train = Vec::new();
    let mut frames = 0;
    for t in &tasks {
        for e in episodes::load(data, t)? {
            frames += e.frames.len();
            let kind = if e.behaviour == Behaviour::Expert { Kind::Expert } else { Kind::Other };
            train.push(TrainEpisode { task: task_index(t), kind, t: e.t, frames: e.frames, success_at: e.success_at });
        }
    }
    let experts_ok = train.iter().filter(|e| e.kind == Kind::Expert && e.success_at.is_some()).count();
    println!("pretraining on {} tasks, {} episodes, {frames} frames ({experts_ok} expert episodes reached success)", tasks.len(), train.len());
    let text = sentences_features(venv)?;
    let started = Instant::now();
    let mut logs = Vec::new();
    let vm = pretrain(&train, &text, cfg, |l| {
        logs.push(*l);
        if l.step % 100 == 0 || l.step + 1 == steps {
            let recent = &logs[logs.len().saturating_sub(50)..];
            let m = |f: fn(&roved_vle::pretrain::StepLog) -> f32| recent.iter().map(f).sum::<f32>() / recent.len() as f32;
            println!(
                "step {:>5}  contrastive {:.3}  ranking {:.3}  rank acc {:.3}  match acc {:.3}  ({:.0} s)",
                l.step,
                m(|l| l.contrastive),
                m(|l| l.ranking),
                m(|l| l.rank_accuracy),
                m(|l| l.match_accuracy),
                started.elapsed().as_secs_f64()
            );
        }
    })?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    vm.save(out)?;
    let log: Vec<serde_json::Value> = logs
        .iter()
        .map(|l| serde_json::json!({"step": l.step, "contrastive": l.contrastive, "ranking": l.ranking, "rank_accuracy": l.rank_accuracy, "match_accuracy": l.match_accuracy}))
        .collect();
    let meta = serde_json::json!({
        "config": format!("{cfg:?}"), "tasks": tasks, "episodes": train.len(), "frames": frames,
        "train_seconds": started.elapsed().as_secs_f64(), "log": log,
    });
    std::fs::write(out.with_extension("log.json"), serde_json::to_string(&meta)?)?;
    println!("weights: {} ({:.0} s of training)", out.display(), started.elapsed().as_secs_f64());
    Ok(())
}

/// What `roved-vle probe` works on.
struct ProbeArgs<'a> {
    venv: &'a Path,
    weights: &'a Path,
    data: &'a Path,
    mesh_detail: f64,
    task: &'a str,
    train_seed: u64,
    eval_seeds: &'a [u64],
    labels: usize,
    steps: usize,
    pair_batch: usize,
    pairs: usize,
    residual: bool,
}

/// Per episode: frozen frame embeddings (`steps x dim`), and the
/// ground-truth reward of every step.
struct Embedded {
    frames: Vec<Vec<f32>>,
    gt: Vec<Vec<f32>>,
}

/// One seed's report rollouts of a task, embedded.
fn embedded_rollouts(a: &ProbeArgs, vle: &dyn Backbone, seed: u64) -> anyhow::Result<Embedded> {
    let data = report_rollouts(a.venv, a.data, a.task, 2, seed, a.mesh_detail)?;
    let mut frames = Vec::new();
    let mut gt = Vec::new();
    for e in episodes::load(&data, a.task)? {
        frames.push(vle.embed_frames(&e.frames)?);
        gt.push(e.gt_rewards);
    }
    Ok(Embedded { frames, gt })
}

fn probe(a: &ProbeArgs, params: &roved_vle::adapters::AdapterParams) -> anyhow::Result<()> {
    use rand::Rng;
    const LEN: usize = 50;
    let vle = roved_vle::load(&BackboneSpec::Roved { weights: a.weights.to_path_buf(), venv: a.venv.to_path_buf() })?;
    let text_row = vle.embed_sentences(&[sentence(a.task).with_context(|| format!("--task {}: not a Meta-World task", a.task))?])?;
    let dim = vle.embed_dim();
    let Embedded { frames, gt } = embedded_rollouts(a, vle.as_ref(), a.train_seed)?;
    let ret = |e: usize, s: usize| -> f32 { gt[e][s..s + LEN].iter().sum() };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.train_seed);
    let lengths: Vec<usize> = frames.iter().map(|f| f.len() / dim).collect();
    // Labelled pairs: segment frames (left, then right) and y(1).
    let (mut pair_frames, mut right_mass) = (Vec::new(), Vec::new());
    for (l, r) in segment_pairs(&lengths, LEN, 4 * a.labels, &mut rng) {
        if right_mass.len() == a.labels {
            break;
        }
        let (gl, gr) = (ret(l.episode, l.start), ret(r.episode, r.start));
        if gl == gr {
            continue;
        }
        let seg = |s: &roved_labeller::report::Seg| frames[s.episode][s.start * dim..(s.start + LEN) * dim].to_vec();
        pair_frames.push([seg(&l), seg(&r)].concat());
        right_mass.push(if gr > gl { 1.0 } else { 0.0 });
    }
    let evals: Vec<_> = a.eval_seeds.iter().map(|&s| embedded_rollouts(a, vle.as_ref(), s)).collect::<anyhow::Result<_>>()?;
    let eval_pairs: Vec<Vec<_>> = evals
        .iter()
        .zip(a.eval_seeds)
        .map(|(e, &s)| segment_pairs(&e.frames.iter().map(|f| f.len() / dim).collect::<Vec<_>>(), LEN, a.pairs, &mut rand_chacha::ChaCha8Rng::seed_from_u64(s)))
        .collect();
    let accuracy = |reward: &dyn Fn(&[f32]) -> anyhow::Result<Vec<f32>>| -> anyhow::Result<Vec<f64>> {
        let mut out = Vec::new();
        for (e, p) in evals.iter().zip(&eval_pairs) {
            let r: Vec<Vec<f32>> = e.frames.iter().map(|f| reward(f)).collect::<anyhow::Result<_>>()?;
            out.push(label_agreement(p, &e.gt, &r).0);
        }
        Ok(out)
    };
    let fmt = |v: &[f64]| {
        let (m, sd) = mean_sd(v);
        format!("{m:.3} +- {sd:.3}")
    };
    let frozen = accuracy(&|e: &[f32]| roved_pref::vle::rewards(e, &text_row).context("embedding sizes"))?;
    println!("{}: {} labelled pairs of seed {}, eval seeds {:?}; frozen label accuracy {}", a.task, right_mass.len(), a.train_seed, a.eval_seeds, fmt(&frozen));
    let shape = roved_vle::adapters::AdapterShape {
        backbone: vle.name().to_string(),
        text_dim: text_row.len(),
        image_dim: dim,
        act_dim: 4,
        hidden: 256,
        out: if a.residual { dim } else { 64 },
        invdyn_hidden: 64,
        residual: a.residual,
    };
    let mut ad = Adapters::new(params, shape)?;
    for step in 1..=a.steps {
        let (mut f, mut y) = (Vec::new(), Vec::new());
        for _ in 0..a.pair_batch.min(right_mass.len()) {
            let i = rng.gen_range(0..right_mass.len());
            f.extend_from_slice(&pair_frames[i]);
            y.push(right_mass[i]);
        }
        let st = ad.step(&text_row, Some(&roved_vle::adapters::PairBatch { frames: &f, right_mass: &y, seg_len: LEN }), None)?;
        if step % (a.steps / 5).max(1) == 0 {
            let acc = accuracy(&|e: &[f32]| Ok(ad.rewards(e, &text_row)?))?;
            println!("  step {step:>5}: preference loss {:.3}, adapted label accuracy {}", st.pref_loss, fmt(&acc));
        }
    }
    Ok(())
}

/// What `roved-vle report` works on.
struct ReportArgs<'a> {
    venv: &'a Path,
    weights: &'a Path,
    data: &'a Path,
    mesh_detail: f64,
    out: &'a Path,
    pairs: usize,
    jobs: usize,
    run: Option<&'a Path>,
}

/// Mean and (population) standard deviation.
fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt())
}

fn run_report(a: &ReportArgs, tasks: &[&str], seeds: &[u64]) -> anyhow::Result<()> {
    let vle = roved_vle::load(&BackboneSpec::Roved { weights: a.weights.to_path_buf(), venv: a.venv.to_path_buf() })?;
    let adapters = match a.run {
        Some(run) => {
            let dir = run.join("checkpoints").join("final");
            let ad = Adapters::from_dir(&dir).with_context(|| format!("the adapters of run {}", run.display()))?;
            anyhow::ensure!(
                ad.shape().backbone == vle.name() && ad.shape().image_dim == vle.embed_dim(),
                "{}: adapters of backbone {:?} ({} dims), the report's VLE is {:?} ({} dims)",
                dir.display(),
                ad.shape().backbone,
                ad.shape().image_dim,
                vle.name(),
                vle.embed_dim()
            );
            Some(ad)
        }
        None => None,
    };
    std::fs::create_dir_all(a.out)?;
    let mut rows = Vec::new();
    let mut curves = serde_json::Map::new();
    for &task in tasks {
        let text = vle.embed_sentences(&[sentence(task).expect("a task sentence")])?;
        // Per seed: label accuracy of the frozen and the adapted VLE, and
        // each expert episode's Spearman (reward against time up to success).
        let (mut acc, mut acc_ad, mut rho, mut rho_ad, mut succ, mut counted_all) = (vec![], vec![], vec![], vec![], 0, 0);
        for (si, &seed) in seeds.iter().enumerate() {
            let data = report_rollouts(a.venv, a.data, task, a.jobs, seed, a.mesh_detail)?;
            let eps: Vec<Episode> = episodes::load(&data, task)?;
            let mut frozen = Vec::new();
            let mut adapted = Vec::new();
            for e in &eps {
                let f = vle.embed_frames(&e.frames)?;
                frozen.push(roved_pref::vle::rewards(&f, &text).context("frame and text embeddings of different sizes")?);
                if let Some(ad) = &adapters {
                    adapted.push(ad.rewards(&f, &text)?);
                }
            }
            let mut task_curves = Vec::new();
            for (k, e) in eps.iter().enumerate().filter(|(_, e)| e.behaviour == Behaviour::Expert) {
                let r = &frozen[k];
                let end = e.success_at.map(|s| s as usize + 1).unwrap_or(r.len()).min(r.len());
                let t: Vec<f32> = (0..end).map(|s| s as f32).collect();
                rho.push(spearman(&t, &r[..end]));
                let mut c = serde_json::json!({"reward": r, "success_at": e.success_at});
                if let Some(ra) = adapted.get(k) {
                    rho_ad.push(spearman(&t, &ra[..end]));
                    c["adapted"] = serde_json::json!(ra);
                }
                task_curves.push(c);
                succ += usize::from(e.success_at.is_some());
            }
            if si == 0 {
                curves.insert(task.to_string(), serde_json::Value::Array(task_curves));
            }
            // VLE labels vs the oracle on segment pairs of length 50 over all
            // episodes (expert, noisy expert, random): the same pairs for both.
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let lengths: Vec<usize> = frozen.iter().map(|r| r.len()).collect();
            let p = segment_pairs(&lengths, 50, a.pairs, &mut rng);
            let gt: Vec<Vec<f32>> = eps.iter().map(|e| e.gt_rewards.clone()).collect();
            let (agree, counted) = label_agreement(&p, &gt, &frozen);
            acc.push(agree);
            counted_all += counted;
            if !adapted.is_empty() {
                acc_ad.push(label_agreement(&p, &gt, &adapted).0);
            }
        }
        let ((am, asd), (rm, _)) = (mean_sd(&acc), mean_sd(&rho));
        let mut line = format!("{task:<18} frozen: label accuracy {am:.3} +- {asd:.3}, spearman {rm:.3}");
        let mut row = serde_json::json!({"task": task, "label_accuracy": acc, "label_accuracy_mean": am, "label_accuracy_sd": asd,
            "spearman": rho, "pairs": counted_all, "expert_episodes": rho.len(), "expert_successes": succ});
        if adapters.is_some() {
            let ((bm, bsd), (sm, _)) = (mean_sd(&acc_ad), mean_sd(&rho_ad));
            line.push_str(&format!(" | adapted: label accuracy {bm:.3} +- {bsd:.3}, spearman {sm:.3}"));
            row["adapted_label_accuracy"] = serde_json::json!(acc_ad);
            row["adapted_label_accuracy_mean"] = serde_json::json!(bm);
            row["adapted_spearman"] = serde_json::json!(rho_ad);
        }
        println!("{line}  ({} expert episodes, {succ} reached success, {} seeds)", rho.len(), seeds.len());
        rows.push(row);
    }
    let mean = |k: &str| mean_sd(&rows.iter().filter_map(|r| r[k].as_f64()).collect::<Vec<_>>()).0;
    let (fm, am) = (mean("label_accuracy_mean"), mean("adapted_label_accuracy_mean"));
    println!("mean label accuracy: frozen {fm:.3}{}", if adapters.is_some() { format!(", adapted {am:.3}") } else { String::new() });
    let report = serde_json::json!({"weights": a.weights.display().to_string(), "run": a.run.map(|r| r.display().to_string()), "seeds": seeds,
        "mesh_detail": a.mesh_detail, "segment_len": 50, "mean_label_accuracy": fm, "mean_adapted_label_accuracy": adapters.as_ref().map(|_| am), "tasks": rows});
    std::fs::write(a.out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    std::fs::write(a.out.join("curves.json"), serde_json::to_string(&curves)?)?;
    let script = a.out.join(".plot_vle.py");
    std::fs::write(&script, include_str!("../../python/plot_vle.py"))?;
    let status = std::process::Command::new(a.venv.join("bin/python")).arg(&script).arg(a.out).status()?;
    let _ = std::fs::remove_file(&script);
    anyhow::ensure!(status.success(), "plotting failed");
    println!("report: {}", a.out.join("report.json").display());
    Ok(())
}

fn throughput(venv: &Path, backbone: &str, weights: &Path, frames: usize, replicas: usize, mesh_detail: f64) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let children: Vec<_> = (0..replicas)
        .map(|_| {
            std::process::Command::new(&exe)
                .args(["throughput", "--worker", "--backbone", backbone, "--frames", &frames.to_string(), "--mesh-detail", &mesh_detail.to_string(), "--venv"])
                .arg(venv)
                .arg("--weights")
                .arg(weights)
                .env("RAYON_NUM_THREADS", "1")
                .stdout(std::process::Stdio::piped())
                .spawn()
        })
        .collect::<Result<_, _>>()?;
    let mut total = 0.0;
    let mut lines = Vec::new();
    for c in children {
        let out = c.wait_with_output()?;
        anyhow::ensure!(out.status.success(), "a throughput worker failed");
        let line = String::from_utf8_lossy(&out.stdout).trim().to_string();
        let v: serde_json::Value = serde_json::from_str(&line)?;
        total += v["frames_per_s"].as_f64().unwrap_or(0.0);
        lines.push(v);
    }
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!(
        "{}",
        serde_json::json!({"backbone": backbone, "replicas": replicas, "cores": cores, "frames_per_s": total, "per_core": total / replicas.min(cores) as f64, "workers": lines})
    );
    Ok(())
}

fn throughput_worker(venv: &Path, backbone: &str, weights: &Path, frames: usize, mesh_detail: f64) -> anyhow::Result<()> {
    let bb: Box<dyn Backbone> = match backbone {
        "roved" => roved_vle::load(&BackboneSpec::Roved { weights: weights.to_path_buf(), venv: venv.to_path_buf() })?,
        "clip-vit-b32" | "clip-rn50" => roved_vle::backbone::random_clip(backbone == "clip-rn50")?,
        b => bail!("unknown backbone {b:?}"),
    };
    anyhow::ensure!(frames > 0, "--frames must be positive");
    let side = if backbone == "roved" { 64 } else { 224 };
    init_python(venv, "egl")?;
    let cam = Camera { mesh_detail, ..Camera::square("corner", side) };
    let dim = bb.embed_dim();
    let mut worker = Worker::new("drawer-close-v3", cam, bb, "bench")?;
    // The snapshots of a random rollout, made in a second, render-less env,
    // episode by episode (each with its scene).
    let mut src = MetaWorld::new("drawer-close-v3", 3, false)?;
    src.reset()?;
    let mut episodes: Vec<(Vec<f64>, Vec<FrameState>)> = vec![(src.snapshot()?.scene, Vec::new())];
    for i in 0..frames {
        let ep = episodes.last_mut().expect("one episode at least");
        ep.1.push(FrameState { seq: i as u64, state: Doubles(src.snapshot()?.state) });
        let step = src.step(&[0.5, ((i as f32) * 0.1).sin(), 0.2, -0.5])?;
        if step.terminated || step.truncated {
            src.reset()?;
            episodes.push((src.snapshot()?.scene, Vec::new()));
        }
    }
    let jobs: Vec<FrameJob> = episodes
        .iter()
        .enumerate()
        .flat_map(|(e, (scene, states))| {
            states.chunks(25).map(move |c| FrameJob {
                job_id: 0,
                actor: 0,
                episode: e as u64,
                scene: Doubles(scene.clone()),
                frames: c.to_vec(),
                learner_epoch: 0,
            })
        })
        .collect();
    // Warm-up on the first few frames.
    let warm = FrameJob { frames: jobs[0].frames[..5.min(jobs[0].frames.len())].to_vec(), ..jobs[0].clone() };
    worker.embed(&warm)?;
    worker.time = Default::default();
    let t = Instant::now();
    for job in &jobs {
        worker.embed(job)?;
    }
    let s = t.elapsed().as_secs_f64();
    let w = worker.time;
    println!(
        "{}",
        serde_json::json!({"mesh_detail": mesh_detail, "frames": w.frames, "seconds": s, "frames_per_s": w.frames as f64 / s, "render_s": w.render.as_secs_f64(), "embed_s": w.embed.as_secs_f64(), "side": side, "bytes_per_embedding": dim * 4})
    );
    Ok(())
}

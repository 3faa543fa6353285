//! `roved-learner-bench`: times the learner's three workloads (one SAC
//! update, one reward-ensemble step, relabelling 100k transitions) with
//! both engines and, given a Python with PyTorch, the same workloads in
//! `services/learner/bench/reference_torch.py`, all on the same thread
//! count; prints ms per operation, GFLOP/s, the machine's measured peak
//! and the roved / PyTorch ratios, as text and JSON.

use anyhow::Context;
use clap::Parser;
use roved_learner::bench;
use roved_runtime::config::{Engine, RewardConfig, SacConfig};
use roved_vle::adapters::AdapterEngine;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(about = "Benchmark the learner's SAC update, reward step and relabelling against PyTorch")]
struct Args {
    /// Compute threads for every engine (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Timed repetitions per workload (median reported).
    #[arg(long, default_value_t = 20)]
    reps: usize,
    /// Engines to time.
    #[arg(long, value_delimiter = ',', default_value = "fused,candle")]
    engines: Vec<String>,
    /// A Python interpreter with PyTorch: also run the PyTorch reference.
    #[arg(long)]
    torch: Option<PathBuf>,
    /// The PyTorch reference script.
    #[arg(long, default_value = "services/learner/bench/reference_torch.py")]
    torch_script: PathBuf,
    /// Time only this workload (sac_update, reward_step, relabel_100k), e.g.
    /// under a profiler.
    #[arg(long)]
    only: Option<String>,
    /// Rounds over all implementations (medians are reported).
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Also write the results here as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Time only ROVED's VLE labels of a round of this many pairs (the
    /// paper's N = 128) against the reward ensemble's P_theta on the same
    /// pairs, and print ms per pair.
    #[arg(long)]
    vle_labels: Option<usize>,
    /// Time only one step of ROVED's adapters (the `[adapt]` defaults) on
    /// the fused engine against candle's autograd, in `--rounds` rounds of
    /// `--reps` steps each, and print ms per step and their ratio.
    #[arg(long)]
    adapt_step: bool,
}

/// Peak f32 FLOP/s of one core: a loop of independent 512-bit (or 256-bit)
/// fused multiply-adds, as many in flight as the core can issue.
#[cfg(target_arch = "x86_64")]
fn fma_peak_one_thread() -> (f64, &'static str) {
    const ITERS: u64 = 100_000_000;
    if std::arch::is_x86_feature_detected!("avx512f") {
        let t = Instant::now();
        // SAFETY: the CPU has AVX-512F (checked above).
        let sink = unsafe { fma_avx512(ITERS) };
        std::hint::black_box(sink);
        (ITERS as f64 * 16.0 * 16.0 * 2.0 / t.elapsed().as_secs_f64(), "avx512f")
    } else if std::arch::is_x86_feature_detected!("fma") {
        let t = Instant::now();
        // SAFETY: the CPU has AVX2 + FMA (checked above).
        let sink = unsafe { fma_avx2(ITERS) };
        std::hint::black_box(sink);
        (ITERS as f64 * 16.0 * 8.0 * 2.0 / t.elapsed().as_secs_f64(), "avx2+fma")
    } else {
        (0.0, "no fma")
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn fma_peak_one_thread() -> (f64, &'static str) {
    (0.0, "not x86_64")
}

/// `$n` independent FMA chains (named locals, so they stay in registers):
/// enough to cover the FMA latency on both ports.
macro_rules! fma_chains {
    ($fma:ident, $set1:ident, $add:ident, $iters:expr, $($acc:ident),+) => {{
        let (a, b) = ($set1(0.999_999), $set1(1e-7));
        $(let mut $acc = $set1(1.0);)+
        for _ in 0..$iters {
            $($acc = $fma($acc, a, b);)+
        }
        let mut sum = $set1(0.0);
        $(sum = $add(sum, $acc);)+
        sum
    }};
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_avx512(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let sum = fma_chains!(_mm512_fmadd_ps, _mm512_set1_ps, _mm512_add_ps, iters, a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15);
    _mm512_reduce_add_ps(sum)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_avx2(iters: u64) -> f32 {
    use std::arch::x86_64::*;
    let sum = fma_chains!(_mm256_fmadd_ps, _mm256_set1_ps, _mm256_add_ps, iters, a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12, a13, a14, a15);
    let mut out = [0f32; 8];
    _mm256_storeu_ps(out.as_mut_ptr(), sum);
    out.iter().sum()
}

/// Peak over `threads` threads running the FMA loop at once.
fn fma_peak(threads: usize) -> (f64, &'static str) {
    let results: Vec<(f64, &str)> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads).map(|_| s.spawn(fma_peak_one_thread)).collect();
        hs.into_iter().map(|h| h.join().expect("fma thread")).collect()
    });
    (results.iter().map(|r| r.0).sum(), results[0].1)
}

/// FLOP/s of one large matrix product (2048^3) with the gemm kernels over
/// the rayon pool: what matrix multiply reaches here.
fn gemm_peak() -> f64 {
    let n = 2048;
    let a = vec![0.5f32; n * n];
    let b = vec![0.25f32; n * n];
    let mut c = vec![0f32; n * n];
    let mut best = f64::MAX;
    for _ in 0..3 {
        let t = Instant::now();
        roved_nn::fused::matmul(n, n, n, &mut c, roved_nn::fused::View::rows(&a, n), roved_nn::fused::View::rows(&b, n), false, |_, _| {});
        best = best.min(t.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best
}

/// Repetitions of workload `w` for `reps` SAC updates: the reward
/// workloads take ~10-30x longer, candle's longest of all.
fn reps_for(w: usize, reps: usize, slow: bool) -> usize {
    let div = [1, 2, 4][w] * if slow { 2 } else { 1 };
    (reps / div).max(2)
}

enum Timer {
    Roved { workloads: Vec<bench::Workload>, slow: bool },
    Torch(TorchServer),
}

impl Timer {
    fn time_ms(&mut self, w: usize, reps: usize) -> anyhow::Result<f64> {
        match self {
            Timer::Roved { workloads, slow } => Ok(workloads[w].time(reps_for(w, reps, *slow))? * 1e3),
            Timer::Torch(t) => t.time_ms(bench::WORKLOADS[w], reps_for(w, reps, false)),
        }
    }
}

/// The PyTorch reference in `--serve` mode: one request per timing.
struct TorchServer {
    child: std::process::Child,
    stdin: std::process::ChildStdin,
    stdout: std::io::BufReader<std::process::ChildStdout>,
    meta: serde_json::Value,
}

impl TorchServer {
    fn start(py: &std::path::Path, script: &std::path::Path, threads: usize) -> anyhow::Result<Self> {
        use std::process::{Command, Stdio};
        let mut child = Command::new(py)
            .arg(script)
            .args(["--threads", &threads.to_string(), "--serve"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("running {} {}", py.display(), script.display()))?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = std::io::BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut server = TorchServer { child, stdin, stdout, meta: serde_json::Value::Null };
        server.meta = server.read().context("the PyTorch reference did not start (is torch installed in that Python?)")?;
        Ok(server)
    }

    fn read(&mut self) -> anyhow::Result<serde_json::Value> {
        use std::io::BufRead;
        let mut line = String::new();
        self.stdout.read_line(&mut line)?;
        anyhow::ensure!(!line.is_empty(), "the PyTorch reference exited (see its error above)");
        serde_json::from_str(&line).with_context(|| format!("PyTorch reference said {line:?}"))
    }

    fn time_ms(&mut self, workload: &str, reps: usize) -> anyhow::Result<f64> {
        use std::io::Write;
        writeln!(self.stdin, "{workload} {reps}")?;
        self.stdin.flush()?;
        let v = self.read()?;
        v["ms"].as_f64().with_context(|| format!("PyTorch reference answered {v}"))
    }
}

impl Drop for TorchServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn engine(name: &str) -> anyhow::Result<Engine> {
    match name {
        "fused" => Ok(Engine::Fused),
        "candle" => Ok(Engine::Candle),
        other => anyhow::bail!("unknown engine {other:?} (fused, candle)"),
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.threads > 0 {
        // For candle's kernels (engine candle); set while this process has
        // no other thread yet.
        std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string());
    }
    roved_nn::set_threads(args.threads);
    let threads = rayon::current_num_threads();
    if let Some(pairs) = args.vle_labels {
        anyhow::ensure!(pairs > 0, "--vle-labels must be positive");
        let (label, probs) = bench::vle_label_round(pairs, args.reps)?;
        let per = |s: f64| s * 1e3 / pairs as f64;
        println!(
            "vle labels of {pairs} pairs on {threads} thread(s): {:.3} ms per pair ({:.1} ms a round); reward ensemble P_theta {:.3} ms per pair; ratio {:.2}",
            per(label),
            label * 1e3,
            per(probs),
            label / probs
        );
        return Ok(());
    }
    anyhow::ensure!(args.rounds > 0, "--rounds must be positive");
    if args.adapt_step {
        return adapt_step(&args, threads);
    }
    let (sac_cfg, reward_cfg) = (SacConfig::default(), RewardConfig::default());
    let row = bench::OBS_DIM + bench::ACT_DIM;
    let flops = [
        ("sac_update", bench::sac_flops(&sac_cfg, sac_cfg.batch_size)),
        ("reward_step", bench::reward_flops(&reward_cfg, row)),
        ("relabel_100k", bench::relabel_flops(&reward_cfg, row, bench::RELABEL_ROWS)),
    ];

    if let Some(o) = &args.only {
        anyhow::ensure!(bench::WORKLOADS.contains(&o.as_str()), "--only {o:?}: one of {:?}", bench::WORKLOADS);
    }
    eprintln!("measuring the machine's peak on {threads} thread(s)...");
    let (fma1, isa) = if args.only.is_some() { (f64::NAN, "skipped") } else { fma_peak(1) };
    let (fma_n, _) = if args.only.is_some() { (f64::NAN, "") } else { fma_peak(threads) };
    let gemm = if args.only.is_some() { f64::NAN } else { gemm_peak() };

    // Each round times every workload on every implementation in turn, so
    // that the implementations compared meet the same spell of a shared
    // machine; figures are medians over rounds.
    let mut impls: Vec<(String, Timer)> = Vec::new();
    for name in &args.engines {
        let e = engine(name)?;
        let workloads = (0..3).map(|w| bench::Workload::new(w, e)).collect::<candle_core::Result<Vec<_>>>()?;
        impls.push((format!("roved-{name}"), Timer::Roved { workloads, slow: e == Engine::Candle }));
    }
    let mut torch_meta = serde_json::Value::Null;
    if let Some(py) = &args.torch {
        let server = TorchServer::start(py, &args.torch_script, threads)?;
        torch_meta = server.meta.clone();
        impls.push(("pytorch".into(), Timer::Torch(server)));
    }
    let mut rounds: Vec<Vec<(String, [f64; 3])>> = Vec::new();
    for round in 0..args.rounds {
        eprintln!("round {}/{}...", round + 1, args.rounds);
        let mut ms = vec![[0.0f64; 3]; impls.len()];
        for w in (0..3).filter(|&w| args.only.as_ref().is_none_or(|o| o == bench::WORKLOADS[w])) {
            for (i, (_, timer)) in impls.iter_mut().enumerate() {
                ms[i][w] = timer.time_ms(w, args.reps)?;
            }
        }
        rounds.push(impls.iter().map(|(n, _)| n.clone()).zip(ms).collect());
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let results: Vec<(String, [f64; 3])> = rounds[0]
        .iter()
        .enumerate()
        .map(|(i, (name, _))| (name.clone(), std::array::from_fn(|w| median(rounds.iter().map(|r| r[i].1[w]).collect()))))
        .collect();

    // Text report.
    println!(
        "learner benchmark, {threads} thread(s); peak: FMA loop {:.0} GFLOP/s on 1 thread ({isa}), {:.0} on {threads}; 2048^3 gemm {:.0} GFLOP/s",
        fma1 / 1e9,
        fma_n / 1e9,
        gemm / 1e9
    );
    println!("{:<14} {:>14} {:>10} {:>9} {:>9}", "workload", "implementation", "ms/op", "GFLOP/s", "% peak");
    for (w, (wname, f)) in flops.iter().enumerate() {
        for (impl_name, ms) in &results {
            let gf = f / (ms[w] / 1e3) / 1e9;
            println!("{wname:<14} {impl_name:>14} {:>10.2} {gf:>9.1} {:>8.0}%", ms[w], 100.0 * gf * 1e9 / fma_n);
        }
    }
    // Ratios to PyTorch: per round (same spell of the machine), then the median.
    let torch = results.iter().position(|r| r.0 == "pytorch").map(|t| {
        results
            .iter()
            .enumerate()
            .map(|(i, _)| std::array::from_fn::<f64, 3, _>(|w| median(rounds.iter().map(|r| r[i].1[w] / r[t].1[w]).collect())))
            .collect::<Vec<_>>()
    });
    if let Some(ratios) = &torch {
        println!("ratio roved / PyTorch, median of {} rounds (below 1: roved faster)", args.rounds);
        for ((impl_name, _), r) in results.iter().zip(ratios).filter(|((n, _), _)| n != "pytorch") {
            let r: Vec<String> = (0..3).map(|w| format!("{}={:.2}", flops[w].0, r[w])).collect();
            println!("  {impl_name:<14} {}", r.join("  "));
        }
    }
    let report = json!({
        "threads": threads,
        "peak": { "fma_1_thread_gflops": fma1 / 1e9, "fma_all_threads_gflops": fma_n / 1e9, "isa": isa, "gemm_2048_gflops": gemm / 1e9 },
        "flops": flops.iter().map(|(k, f)| (k.to_string(), json!(f))).collect::<serde_json::Map<_, _>>(),
        "ms": results.iter().map(|(k, ms)| (k.clone(), json!({ "sac_update": ms[0], "reward_step": ms[1], "relabel_100k": ms[2] }))).collect::<serde_json::Map<_, _>>(),
        "rounds": args.rounds,
        "ms_per_round": rounds.iter().map(|r| r.iter().map(|(k, ms)| (k.clone(), json!(ms))).collect::<serde_json::Map<_, _>>()).collect::<Vec<_>>(),
        "ratio_to_pytorch": torch.map(|ratios| results.iter().zip(ratios).filter(|((k, _), _)| k != "pytorch").map(|((k, _), r)| (k.clone(), json!({ "sac_update": r[0], "reward_step": r[1], "relabel_100k": r[2] }))).collect::<serde_json::Map<_, _>>()),
        "pytorch": torch_meta,
    });
    let text = serde_json::to_string_pretty(&report)?;
    println!("{text}");
    if let Some(p) = &args.json {
        std::fs::write(p, &text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// `--adapt-step`: both engines in turn each round, so that they meet the
/// same spell of a shared machine; the ratio is the median of the rounds'.
fn adapt_step(args: &Args, threads: usize) -> anyhow::Result<()> {
    let mut fused = bench::AdaptStep::new(AdapterEngine::Fused)?;
    let mut candle = bench::AdaptStep::new(AdapterEngine::Candle)?;
    let flops = fused.flops();
    let (mut f_ms, mut c_ms, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..args.rounds {
        let f = bench::time_it(2, args.reps, || fused.run_once())? * 1e3;
        let c = bench::time_it(2, args.reps, || candle.run_once())? * 1e3;
        eprintln!("round {}/{}: fused {f:.2} ms, candle {c:.2} ms", round + 1, args.rounds);
        f_ms.push(f);
        c_ms.push(c);
        ratios.push(f / c);
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (f, c, r) = (median(f_ms), median(c_ms), median(ratios));
    println!(
        "adapter step on {threads} thread(s), {:.2} GFLOP: fused {f:.2} ms ({:.1} GFLOP/s), candle {c:.2} ms ({:.1} GFLOP/s); ratio fused / candle {r:.3} (median of {} rounds of {} steps)",
        flops / 1e9,
        flops / f / 1e6,
        flops / c / 1e6,
        args.rounds,
        args.reps
    );
    Ok(())
}

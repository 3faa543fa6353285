//! The learner benchmark's workloads and their floating-point work
//! (`roved-learner-bench`, see BENCHMARKS.md). Each workload is exactly
//! what the learner runs, built from the paper's sizes:
//!
//! - one SAC update: batch 512, actor `39-256-256-256-8`, twin critics
//!   `43-256-256-256-1`, targets, temperature, Adam;
//! - one reward-ensemble step: 3 members `43-256-256-256-1` over 128 pairs
//!   of two 50-step segments (12,800 rows), Bradley-Terry loss, Adam;
//! - relabelling 100,000 transitions with the ensemble mean (forward only);
//! - ROVED's VLE labels of one round (Eq. 4-5): N = 128 pairs of 50-step
//!   segments with the own VLE's 128-d frame embeddings, gathered from a
//!   replay buffer of 20,000 steps, through the adapters (256-64), timed
//!   against the reward ensemble's P_theta on the same pairs (the part of
//!   the round PEBBLE pays too);
//! - one step of ROVED's adapters (Sec. IV-B) at the `[adapt]` defaults:
//!   G_I `128-256-64` over 32 oracle pairs of two 50-frame segments and 256
//!   replay transitions twice (3,712 rows), G_L on the sentence, f
//!   `128-64-4`, Bradley-Terry and inverse-dynamics losses, Adam; timed on
//!   the fused engine against candle's autograd.

use crate::replay::{Batch, ReplayBuffer};
use crate::reward_model::{PreferenceBuffer, RewardEnsemble};
use crate::roved::Roved;
use crate::sac::Sac;
use candle_core::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roved_nn::FusedMlp;
use roved_proto::{Floats, SegmentRef, Transition};
use roved_runtime::config::{AdaptConfig, ComputeSection, Engine, FilterConfig, Method, RewardConfig, SacConfig};
use roved_vle::adapters::{AdapterEngine, Adapters, PairBatch, TransitionBatch};
use std::time::Instant;

pub const OBS_DIM: usize = roved_proto::META_WORLD_OBS_DIM;
pub const ACT_DIM: usize = roved_proto::META_WORLD_ACTION_DIM;
pub const RELABEL_ROWS: usize = 100_000;
/// The learner relabels in chunks of this many rows.
pub const RELABEL_CHUNK: usize = 10_000;

/// Multiply-adds of one forward pass per row.
fn forward_macs(dims: &[usize]) -> u64 {
    dims.windows(2).map(|w| (w[0] * w[1]) as u64).sum()
}

/// Multiply-adds of one backward pass per row: weight gradients of every
/// layer if `weights`, input gradients of every layer but the first unless
/// `input` (then all).
fn backward_macs(dims: &[usize], weights: bool, input: bool) -> u64 {
    let per_layer: Vec<u64> = dims.windows(2).map(|w| (w[0] * w[1]) as u64).collect();
    let dw: u64 = if weights { per_layer.iter().sum() } else { 0 };
    let dx: u64 = per_layer.iter().skip(usize::from(!input)).sum();
    dw + dx
}

/// Floating-point operations (2 per multiply-add, matrix products only) of
/// one SAC update with the actor and temperature step.
pub fn sac_flops(cfg: &SacConfig, batch: usize) -> f64 {
    let actor = FusedMlp::dims(OBS_DIM, cfg.hidden, cfg.layers, 2 * ACT_DIM);
    let critic = FusedMlp::dims(OBS_DIM + ACT_DIM, cfg.hidden, cfg.layers, 1);
    let (af, cf) = (forward_macs(&actor), forward_macs(&critic));
    let critic_step = af + 2 * cf + 2 * (cf + backward_macs(&critic, true, false));
    let actor_step = af + 2 * cf + 2 * backward_macs(&critic, false, true) + backward_macs(&actor, true, false);
    2.0 * batch as f64 * (critic_step + actor_step) as f64
}

/// Floating-point operations of one reward-ensemble step.
pub fn reward_flops(cfg: &RewardConfig, row_dim: usize) -> f64 {
    let dims = FusedMlp::dims(row_dim, cfg.hidden, cfg.layers, 1);
    let rows = cfg.batch_size * 2 * cfg.segment_len as usize;
    2.0 * (cfg.ensemble * rows) as f64 * (forward_macs(&dims) + backward_macs(&dims, true, false)) as f64
}

/// Floating-point operations of relabelling `rows` transitions.
pub fn relabel_flops(cfg: &RewardConfig, row_dim: usize, rows: usize) -> f64 {
    let dims = FusedMlp::dims(row_dim, cfg.hidden, cfg.layers, 1);
    2.0 * (cfg.ensemble * rows) as f64 * forward_macs(&dims) as f64
}

/// Seconds per call of `f`: `warmup` untimed calls, then the median of
/// `reps` timed ones.
pub fn time_it(warmup: usize, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..warmup {
        f()?;
    }
    let mut times = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

fn random(rng: &mut impl Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

/// A SAC batch of random transitions.
pub fn random_batch(rng: &mut impl Rng, n: usize) -> Batch {
    Batch {
        n,
        obs: random(rng, n * OBS_DIM),
        action: random(rng, n * ACT_DIM),
        reward: random(rng, n),
        next_obs: random(rng, n * OBS_DIM),
        not_done: vec![1.0; n],
    }
}

fn preferences(rng: &mut impl Rng, cfg: &RewardConfig, pairs: usize) -> PreferenceBuffer {
    let (row, len) = (OBS_DIM + ACT_DIM, cfg.segment_len as usize);
    let mut prefs = PreferenceBuffer::new(row, len);
    for _ in 0..pairs {
        prefs.push(&random(rng, row * len), &random(rng, row * len), rng.gen_range(0..2) as f32);
    }
    prefs
}

/// One of the three workloads, set up once for an engine and timed as often
/// as asked (state carries over, as in training).
pub enum Workload {
    Sac { sac: Box<Sac>, batches: Vec<Batch>, rng: ChaCha8Rng, next: usize },
    Reward { ens: Box<RewardEnsemble>, prefs: PreferenceBuffer, rng: ChaCha8Rng },
    Relabel { ens: Box<RewardEnsemble>, rows: Vec<f32> },
}

/// The workloads' names, in the order of [`Workload::new`]'s `which`.
pub const WORKLOADS: [&str; 3] = ["sac_update", "reward_step", "relabel_100k"];

impl Workload {
    /// Workload `which` (index into [`WORKLOADS`]) on `engine`, paper sizes.
    pub fn new(which: usize, engine: Engine) -> Result<Self> {
        let compute = ComputeSection { engine, ..Default::default() };
        let (sac_cfg, reward_cfg) = (SacConfig::default(), RewardConfig::default());
        Ok(match which {
            0 => {
                let mut rng = ChaCha8Rng::seed_from_u64(1);
                let batches = (0..4).map(|_| random_batch(&mut rng, sac_cfg.batch_size)).collect();
                Workload::Sac { sac: Box::new(Sac::new(&sac_cfg, &compute, OBS_DIM, ACT_DIM)?), batches, rng, next: 0 }
            }
            1 => {
                let mut rng = ChaCha8Rng::seed_from_u64(2);
                // A buffer of 1,000 labelled pairs; sampling the batch is part of the step.
                let prefs = preferences(&mut rng, &reward_cfg, 1000);
                Workload::Reward { ens: Box::new(RewardEnsemble::new(&reward_cfg, &compute, OBS_DIM + ACT_DIM)?), prefs, rng }
            }
            _ => {
                let mut rng = ChaCha8Rng::seed_from_u64(3);
                let rows = random(&mut rng, RELABEL_ROWS * (OBS_DIM + ACT_DIM));
                Workload::Relabel { ens: Box::new(RewardEnsemble::new(&reward_cfg, &compute, OBS_DIM + ACT_DIM)?), rows }
            }
        })
    }

    /// One operation: an update, a training step, or relabelling
    /// [`RELABEL_ROWS`] rows in the learner's chunks.
    pub fn run_once(&mut self) -> Result<()> {
        match self {
            Workload::Sac { sac, batches, rng, next } => {
                let b = &batches[*next % batches.len()];
                *next += 1;
                sac.update(b, &b.reward, rng).map(|_| ())
            }
            Workload::Reward { ens, prefs, rng } => ens.train(prefs, 1, rng).map(|_| ()),
            Workload::Relabel { ens, rows } => {
                for chunk in rows.chunks(RELABEL_CHUNK * (OBS_DIM + ACT_DIM)) {
                    ens.predict(chunk, chunk.len() / (OBS_DIM + ACT_DIM))?;
                }
                Ok(())
            }
        }
    }

    /// Median seconds per operation over `reps` (after one untimed warm-up).
    pub fn time(&mut self, reps: usize) -> Result<f64> {
        time_it(1, reps, || self.run_once())
    }
}

/// The own VLE's embedding size.
pub const VLE_DIM: usize = 128;

/// Median seconds of one round's VLE labels (`pairs` pairs) and of the
/// reward ensemble's probabilities on the same pairs, over `reps` rounds.
pub fn vle_label_round(pairs: usize, reps: usize) -> std::result::Result<(f64, f64), crate::LearnerError> {
    const STEPS: u64 = 20_000;
    const EPISODE: u64 = 500;
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let seg = RewardConfig::default().segment_len;
    let mut replay = ReplayBuffer::new(OBS_DIM, ACT_DIM, STEPS as usize);
    replay.fix_emb_dim(VLE_DIM);
    for seq in 0..STEPS {
        let t = Transition {
            seq,
            episode: seq / EPISODE,
            t: (seq % EPISODE) as u32,
            obs: Floats(random(&mut rng, OBS_DIM)),
            action: Floats(random(&mut rng, ACT_DIM)),
            next_obs: Floats(random(&mut rng, OBS_DIM)),
            truncated: seq % EPISODE == EPISODE - 1,
            ..Default::default()
        };
        replay.push(0, &t, 0.0);
        replay.set_embedding(0, seq, &random(&mut rng, VLE_DIM));
    }
    let mut roved = Roved::new(Method::Roved, &FilterConfig::default(), &AdaptConfig::default(), AdapterEngine::Fused);
    roved.set_instruction(random(&mut rng, VLE_DIM), "roved", ACT_DIM)?;
    let segment = |rng: &mut ChaCha8Rng| {
        let episode = rng.gen_range(0..STEPS / EPISODE);
        SegmentRef { actor: 0, start_seq: episode * EPISODE + rng.gen_range(0..EPISODE - seg as u64), len: seg }
    };
    let refs: Vec<(SegmentRef, SegmentRef)> = (0..pairs).map(|_| (segment(&mut rng), segment(&mut rng))).collect();
    let rows: Vec<(Vec<f32>, Vec<f32>)> =
        refs.iter().map(|(l, r)| (replay.segment(l).expect("stored").rows, replay.segment(r).expect("stored").rows)).collect();
    let rows: Vec<(&[f32], &[f32])> = rows.iter().map(|(l, r)| (l.as_slice(), r.as_slice())).collect();
    let ens = RewardEnsemble::new(&RewardConfig::default(), &ComputeSection::default(), OBS_DIM + ACT_DIM)?;
    let label = time_it(1, reps, || {
        let labels = roved.labels(&replay, &refs).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        match labels.iter().all(Option::is_some) {
            true => Ok(()),
            false => Err(candle_core::Error::Msg("a pair went unlabelled".into())),
        }
    })?;
    let probs = time_it(1, reps, || ens.pair_probs(&rows).map(|_| ()))?;
    Ok((label, probs))
}

/// One adapter step's data and the adapters it trains (state carries
/// over from step to step, as in a run).
pub struct AdaptStep {
    adapters: Adapters,
    text: Vec<f32>,
    frames: Vec<f32>,
    right_mass: Vec<f32>,
    seg_len: usize,
    now: Vec<f32>,
    next: Vec<f32>,
    actions: Vec<f32>,
}

impl AdaptStep {
    /// The `[adapt]` defaults on the own VLE's embeddings, on `engine`:
    /// the adapters a `roved` run makes.
    pub fn new(engine: AdapterEngine) -> Result<Self> {
        let cfg = AdaptConfig::default();
        let seg_len = RewardConfig::default().segment_len as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let text = random(&mut rng, VLE_DIM);
        let mut roved = Roved::new(Method::Roved, &FilterConfig::default(), &cfg, engine);
        roved.set_instruction(text.clone(), "roved", ACT_DIM).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let adapters = roved.take_adapters().ok_or_else(|| candle_core::Error::Msg("method roved made no adapters".into()))?;
        Ok(AdaptStep {
            adapters,
            text,
            frames: random(&mut rng, cfg.pair_batch * 2 * seg_len * VLE_DIM),
            right_mass: (0..cfg.pair_batch).map(|_| rng.gen_range(0..2) as f32).collect(),
            seg_len,
            now: random(&mut rng, cfg.invdyn_batch * VLE_DIM),
            next: random(&mut rng, cfg.invdyn_batch * VLE_DIM),
            actions: random(&mut rng, cfg.invdyn_batch * ACT_DIM),
        })
    }

    pub fn run_once(&mut self) -> Result<()> {
        let pairs = PairBatch { frames: &self.frames, right_mass: &self.right_mass, seg_len: self.seg_len };
        let trans = TransitionBatch { now: &self.now, next: &self.next, actions: &self.actions };
        self.adapters.step(&self.text, Some(&pairs), Some(&trans)).map(|_| ())
    }

    /// Floating-point operations of the step's matrix products.
    pub fn flops(&self) -> f64 {
        let s = self.adapters.shape();
        let g = [s.image_dim, s.hidden, s.out];
        let f = [2 * s.out, s.invdyn_hidden, s.act_dim];
        let rows = self.frames.len() / s.image_dim + 2 * self.now.len() / s.image_dim;
        let n = self.actions.len() / s.act_dim;
        2.0 * (rows as u64 * (forward_macs(&g) + backward_macs(&g, true, false)) + n as u64 * (forward_macs(&f) + backward_macs(&f, true, true))) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flop_counts_by_hand() {
        // Critic 43-256-256-256-1: 11008 + 65536 + 65536 + 256 = 142336 MACs.
        let critic = FusedMlp::dims(43, 256, 3, 1);
        assert_eq!(forward_macs(&critic), 142_336);
        // Backward with weights, no first-layer input gradient: 142336 + 131328.
        assert_eq!(backward_macs(&critic, true, false), 142_336 + 131_328);
        assert_eq!(backward_macs(&critic, false, true), 142_336);
        // Reward step: 3 members x 12,800 rows x (fwd + bwd) x 2.
        let f = reward_flops(&RewardConfig::default(), 43);
        assert_eq!(f, 2.0 * 3.0 * 12_800.0 * (142_336.0 + 142_336.0 + 131_328.0));
        // The SAC update is about 2.3 GFLOP at batch 512 (~2.7 when the
        // critics' unused weight gradients in the actor step are counted).
        let s = sac_flops(&SacConfig::default(), 512);
        assert!((2.2e9..2.5e9).contains(&s), "{s}");
    }

    #[test]
    fn the_adapter_step_trains_on_both_engines_and_counts_its_products() {
        for engine in [AdapterEngine::Fused, AdapterEngine::Candle] {
            let mut w = AdaptStep::new(engine).unwrap();
            w.run_once().unwrap();
            assert_eq!(w.adapters.steps(), 1);
            // 3,712 G_I rows x (49,152 forward + 49,152 weight-gradient +
            // 16,384 hidden-gradient MACs) + 256 f rows x (8,448 forward +
            // 8,448 weight-gradient + 8,448 input-gradient).
            assert_eq!(w.flops(), 2.0 * (3712.0 * 114_688.0 + 256.0 * 25_344.0));
        }
    }

    #[test]
    fn the_vle_label_round_labels_every_pair_and_times_both_parts() {
        let (label, probs) = vle_label_round(3, 1).unwrap();
        assert!(label > 0.0 && probs > 0.0, "{label} {probs}");
    }
}

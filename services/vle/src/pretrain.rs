//! Pretraining roved's own VLE ([`crate::own`]) on rendered rollouts, in
//! the spirit of LIV (Ma et al. 2023): a language-image contrastive term
//! and a time-contrastive term, both on the cosine of paper Eq. 3.
//!
//! Each step draws `tasks_per_batch` distinct tasks and, per task `k` with
//! sentence `l_k`, four frames: two of an expert episode before its first
//! success, `o_early` and `o_late` (at least `min_gap` steps apart), a goal
//! frame `o_goal` (at or after the expert's success) and a frame `o_neg`
//! of a random or unsuccessful noisy rollout. With `s(o, l) = <F_I(o),
//! F_L(l)>` (both unit length):
//!
//! - contrastive: InfoNCE both ways between the goal frames and the batch's
//!   sentences, logits `s(o_goal_i, l_k) / temperature`;
//! - time-contrastive: `softplus(-(s(o_late) - s(o_early)) / rank_temperature)`
//!   and `softplus(-(s(o_goal) - s(o_neg)) / rank_temperature)` against the
//!   task's own sentence, so that later expert frames sit closer to it.
//!
//! Frames are shifted by up to `shift` pixels (edges repeated) as
//! augmentation. The MiniLM sentence features are computed once, outside.

use crate::own::{frame_pixels, Trainable, IMAGE_SIZE};
use crate::preprocess::Rgb8;
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Whether an episode shows the task being done.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Expert,
    /// Random or noisy behaviour.
    Other,
}

/// One rendered episode of task `task` (an index into the sentences).
#[derive(Debug, Clone)]
pub struct TrainEpisode {
    pub task: usize,
    pub kind: Kind,
    pub t: Vec<u32>,
    pub frames: Vec<Rgb8>,
    pub success_at: Option<u32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PretrainConfig {
    pub steps: usize,
    pub tasks_per_batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub temperature: f64,
    pub rank_temperature: f64,
    pub min_gap: u32,
    pub shift: i32,
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            steps: 1500,
            tasks_per_batch: 32,
            lr: 3e-4,
            weight_decay: 1e-4,
            temperature: 0.1,
            rank_temperature: 0.05,
            min_gap: 10,
            shift: 4,
            seed: 1,
        }
    }
}

/// One logged step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLog {
    pub step: usize,
    pub contrastive: f32,
    pub ranking: f32,
    /// Share of the batch's ordered pairs (late vs early, goal vs neg)
    /// that the model ranks right.
    pub rank_accuracy: f32,
    /// Share of goal frames whose best-matching sentence is their own.
    pub match_accuracy: f32,
}

/// A frame moved by (dx, dy), edges repeated.
pub fn shifted(img: &Rgb8, dx: i32, dy: i32) -> Rgb8 {
    let (w, h) = (img.width as i32, img.height as i32);
    let mut data = Vec::with_capacity(img.data.len());
    for y in 0..h {
        let sy = (y - dy).clamp(0, h - 1);
        for x in 0..w {
            let sx = (x - dx).clamp(0, w - 1);
            let i = ((sy * w + sx) * 3) as usize;
            data.extend_from_slice(&img.data[i..i + 3]);
        }
    }
    Rgb8 { width: img.width, height: img.height, data }
}

/// Per task: its expert episodes and its other episodes.
struct ByTask {
    tasks: Vec<usize>,
    expert: Vec<Vec<usize>>,
    other: Vec<Vec<usize>>,
}

fn by_task(data: &[TrainEpisode]) -> ByTask {
    let n = data.iter().map(|e| e.task + 1).max().unwrap_or(0);
    let (mut expert, mut other) = (vec![vec![]; n], vec![vec![]; n]);
    for (i, e) in data.iter().enumerate() {
        match e.kind {
            Kind::Expert => expert[e.task].push(i),
            // An unsuccessful rollout is a negative; a lucky success is not.
            Kind::Other if e.success_at.is_none() => other[e.task].push(i),
            Kind::Other => {}
        }
    }
    let tasks = (0..n).filter(|&k| !expert[k].is_empty() && !other[k].is_empty()).collect();
    ByTask { tasks, expert, other }
}

/// The four frames of one task for one step: early, late, goal, neg.
fn draw(data: &[TrainEpisode], b: &ByTask, task: usize, cfg: &PretrainConfig, rng: &mut impl Rng) -> Option<[Rgb8; 4]> {
    let e = &data[*b.expert[task].choose(rng)?];
    let last = e.t.len().checked_sub(1)?;
    // Progress part: up to the first success (all of it if none).
    let end = e.success_at.map(|s| e.t.iter().position(|&t| t >= s).unwrap_or(last)).unwrap_or(last);
    let goal_from = e.success_at.map(|_| end).unwrap_or(last - last / 10);
    let pairs: Vec<(usize, usize)> = (0..=end).flat_map(|i| (i + 1..=end).map(move |j| (i, j))).filter(|&(i, j)| e.t[j] - e.t[i] >= cfg.min_gap).collect();
    let &(i, j) = pairs.choose(rng)?;
    let g = rng.gen_range(goal_from..=last);
    let o = &data[*b.other[task].choose(rng)?];
    let n = rng.gen_range(0..o.frames.len());
    let mut aug = |img: &Rgb8| shifted(img, rng.gen_range(-cfg.shift..=cfg.shift), rng.gen_range(-cfg.shift..=cfg.shift));
    Some([aug(&e.frames[i]), aug(&e.frames[j]), aug(&e.frames[g]), aug(&o.frames[n])])
}

/// Trains a fresh image tower and text projection. `text_features` are
/// the MiniLM embeddings `[n_tasks, 384]` of every task's sentence, in
/// the order of `TrainEpisode::task`. `log` sees every step.
pub fn pretrain(data: &[TrainEpisode], text_features: &Tensor, cfg: &PretrainConfig, mut log: impl FnMut(&StepLog)) -> Result<VarMap> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = Trainable::new(VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let b = by_task(data);
    if b.tasks.len() < 2 {
        candle_core::bail!("pretraining needs at least two tasks with expert and unsuccessful episodes, got {}", b.tasks.len());
    }
    let mut opt = AdamW::new(vm.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: cfg.weight_decay, ..Default::default() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let per = cfg.tasks_per_batch.min(b.tasks.len());
    for step in 0..cfg.steps {
        let mut tasks: Vec<usize> = b.tasks.choose_multiple(&mut rng, per).copied().collect();
        let mut frames: Vec<Rgb8> = Vec::with_capacity(4 * per);
        tasks.retain(|&k| match draw(data, &b, k, cfg, &mut rng) {
            Some(f) => {
                frames.extend(f);
                true
            }
            None => false,
        });
        let n = tasks.len();
        if n < 2 {
            continue;
        }
        let x = Tensor::from_vec(frame_pixels(&frames), (4 * n, 3, IMAGE_SIZE, IMAGE_SIZE), &dev)?;
        let img = model.embed_pixels(&x)?.reshape((n, 4, ()))?; // n, 4, d
        let idx = Tensor::from_vec(tasks.iter().map(|&k| k as u32).collect::<Vec<_>>(), n, &dev)?;
        let txt = model.embed_text_features(&text_features.index_select(&idx, 0)?)?; // n, d
                                                                                     // s(o, own sentence) for the four frames: n x 4.
        let own = img.broadcast_mul(&txt.unsqueeze(1)?)?.sum(D::Minus1)?;
        let goal = img.narrow(1, 2, 1)?.squeeze(1)?; // n, d
        let logits = (goal.matmul(&txt.t()?)? / cfg.temperature)?;
        let labels = Tensor::arange(0u32, n as u32, &dev)?;
        let nce = ((candle_nn::loss::cross_entropy(&logits, &labels)? + candle_nn::loss::cross_entropy(&logits.t()?, &labels)?)? * 0.5)?;
        let col = |c: usize| own.narrow(1, c, 1);
        let margins = Tensor::cat(&[(col(1)? - col(0)?)?, (col(2)? - col(3)?)?], 1)?; // n x 2
        let softplus = |x: &Tensor| -> Result<Tensor> { (x.neg()?.exp()? + 1.0)?.log() };
        let rank = softplus(&(&margins / cfg.rank_temperature)?)?.mean_all()?;
        let loss = (&nce + &rank)?;
        opt.backward_step(&loss)?;
        let m: Vec<f32> = margins.flatten_all()?.to_vec1()?;
        let best: Vec<u32> = logits.argmax(1)?.to_vec1()?;
        log(&StepLog {
            step,
            contrastive: nce.to_scalar()?,
            ranking: rank.to_scalar()?,
            rank_accuracy: m.iter().filter(|&&v| v > 0.0).count() as f32 / m.len() as f32,
            match_accuracy: best.iter().enumerate().filter(|(i, &b)| *i as u32 == b).count() as f32 / n as f32,
        });
    }
    Ok(vm)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Synthetic episodes: task k's frames are tinted by channel k % 3 and
    /// an expert's frames brighten with time; other episodes stay dark.
    fn synthetic() -> Vec<TrainEpisode> {
        let frame = |k: usize, level: u8| {
            let mut data = vec![20u8; 64 * 64 * 3];
            for px in data.chunks_exact_mut(3) {
                px[k % 3] = level;
                px[(k + 1) % 3] = if k >= 3 { level / 2 } else { 20 };
            }
            Rgb8 { width: 64, height: 64, data }
        };
        let mut out = Vec::new();
        for k in 0..6 {
            let t: Vec<u32> = (0..20).map(|i| i * 5).collect();
            let ex = t.iter().map(|&s| frame(k, 40 + (s * 2) as u8)).collect();
            out.push(TrainEpisode { task: k, kind: Kind::Expert, t: t.clone(), frames: ex, success_at: Some(80) });
            let other = t.iter().map(|&s| frame(k, 40 + (s % 7) as u8)).collect();
            out.push(TrainEpisode { task: k, kind: Kind::Other, t, frames: other, success_at: None });
        }
        out
    }

    #[test]
    fn shift_moves_pixels_and_repeats_edges() {
        let img = Rgb8 { width: 3, height: 1, data: vec![1, 1, 1, 2, 2, 2, 3, 3, 3] };
        assert_eq!(shifted(&img, 1, 0).data, vec![1, 1, 1, 1, 1, 1, 2, 2, 2]);
        assert_eq!(shifted(&img, -1, 0).data, vec![2, 2, 2, 3, 3, 3, 3, 3, 3]);
        assert_eq!(shifted(&img, 0, 5).data, img.data);
    }

    #[test]
    fn pretraining_learns_time_order_and_task_match_on_synthetic_rollouts() {
        let data = synthetic();
        // Distinct, fixed "sentence features" per task.
        let feats: Vec<f32> = (0..6).flat_map(|k| (0..384).map(move |i| if i % 6 == k { 1.0 } else { 0.0 })).collect();
        let text = Tensor::from_vec(feats, (6, 384), &Device::Cpu).unwrap();
        let cfg = PretrainConfig { steps: 80, tasks_per_batch: 6, lr: 1e-3, shift: 2, ..Default::default() };
        let mut logs = Vec::new();
        let vm = pretrain(&data, &text, &cfg, |l| logs.push(*l)).unwrap();
        assert_eq!(logs.len(), 80);
        let mean = |s: &[StepLog], f: fn(&StepLog) -> f32| s.iter().map(f).sum::<f32>() / s.len() as f32;
        let (first, last) = (&logs[..10], &logs[70..]);
        assert!(mean(last, |l| l.ranking + l.contrastive) < 0.6 * mean(first, |l| l.ranking + l.contrastive), "loss fell: {:?} -> {:?}", first[0], last[9]);
        assert!(mean(last, |l| l.rank_accuracy) > 0.9, "{:?}", &last[..3]);
        assert!(mean(last, |l| l.match_accuracy) > 0.9, "{:?}", &last[..3]);
        // The trained towers, read back from the VarMap, order an expert
        // episode of task 0 by time against its sentence.
        let m = Trainable::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        let e = &data[0];
        let x = Tensor::from_vec(frame_pixels(&e.frames), (e.frames.len(), 3, 64, 64), &Device::Cpu).unwrap();
        let img = m.embed_pixels(&x).unwrap();
        let txt = m.embed_text_features(&text.narrow(0, 0, 1).unwrap()).unwrap();
        let r: Vec<f32> = img.matmul(&txt.t().unwrap()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(r[16] > r[2] && r[10] > r[0], "{r:?}");
    }

    #[test]
    fn too_few_usable_tasks_is_an_error() {
        let mut data = synthetic();
        data.retain(|e| e.task == 0);
        let text = Tensor::zeros((6, 384), DType::F32, &Device::Cpu).unwrap();
        let e = pretrain(&data, &text, &PretrainConfig { steps: 1, ..Default::default() }, |_| {}).err().expect("must fail").to_string();
        assert!(e.contains("at least two tasks"), "{e}");
    }
}

//! Choosing segment pairs to query (PEBBLE): uniform, or the N pairs on
//! which the reward ensemble disagrees most (std of P[sigma_1 > sigma_0]
//! across members) out of a larger uniform pool. Both draw from the newest
//! `window` episodes of the replay buffer (0: all of it), as B-Pref draws
//! from the last 100 episodes its reward model keeps.

use crate::replay::{ReplayBuffer, Segment};
use crate::reward_model::RewardEnsemble;
use candle_core::Result;
use rand::Rng;

/// Which segments a round draws: of `len` steps, from the newest `window`
/// episodes (0: all), accepted by `keep`.
pub struct Draw<'a> {
    pub len: usize,
    pub window: u64,
    pub keep: &'a dyn Fn(&Segment) -> bool,
}

/// Up to `n` uniformly drawn pairs (fewer if the buffer has no segments).
pub fn uniform(replay: &ReplayBuffer, n: usize, len: usize, window: u64, rng: &mut impl Rng) -> Vec<(Segment, Segment)> {
    uniform_where(replay, n, &Draw { len, window, keep: &|_| true }, rng)
}

/// Up to `n` uniformly drawn pairs of segments that `draw.keep` accepts (a
/// refused segment is drawn again, up to `20 n` draws in all).
pub fn uniform_where(replay: &ReplayBuffer, n: usize, draw: &Draw, rng: &mut impl Rng) -> Vec<(Segment, Segment)> {
    let (len, window, keep) = (draw.len, draw.window, draw.keep);
    let mut out = Vec::with_capacity(n);
    let mut half: Option<Segment> = None;
    for _ in 0..20 * n.max(1) {
        if out.len() == n {
            break;
        }
        let Some(s) = replay.sample_segment(rng, len, window) else { break };
        if !keep(&s) {
            continue;
        }
        match half.take() {
            None => half = Some(s),
            Some(l) => out.push((l, s)),
        }
    }
    out
}

/// Sample standard deviation across members, per pair.
pub fn disagreement(probs: &[Vec<f32>]) -> Vec<f32> {
    let m = probs.len() as f32;
    (0..probs[0].len())
        .map(|i| {
            let mean = probs.iter().map(|p| p[i]).sum::<f32>() / m;
            let var = probs.iter().map(|p| (p[i] - mean).powi(2)).sum::<f32>() / (m - 1.0).max(1.0);
            var.sqrt()
        })
        .collect()
}

/// The `n` pairs of highest ensemble disagreement among `n * factor` uniform ones.
pub fn by_disagreement(
    replay: &ReplayBuffer,
    ensemble: &RewardEnsemble,
    n: usize,
    factor: usize,
    draw: &Draw,
    rng: &mut impl Rng,
) -> Result<Vec<(Segment, Segment)>> {
    let pool = uniform_where(replay, n * factor, draw, rng);
    if pool.len() <= n {
        return Ok(pool);
    }
    let mut scores = Vec::with_capacity(pool.len());
    for chunk in pool.chunks(256) {
        let refs: Vec<(&[f32], &[f32])> = chunk.iter().map(|(a, b)| (a.rows.as_slice(), b.rows.as_slice())).collect();
        scores.extend(disagreement(&ensemble.pair_probs(&refs)?));
    }
    Ok(top_n(pool, &scores, n))
}

/// The `n` items of highest score, highest first.
pub fn top_n<T>(items: Vec<T>, scores: &[f32], n: usize) -> Vec<T> {
    let mut order: Vec<usize> = (0..items.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    order.truncate(n);
    let mut slots: Vec<Option<T>> = items.into_iter().map(Some).collect();
    order.into_iter().map(|i| slots[i].take().expect("each index once")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disagreement_is_the_member_std() {
        let probs = vec![vec![0.5, 0.0], vec![0.5, 1.0], vec![0.5, 0.5]];
        let d = disagreement(&probs);
        assert_eq!(d[0], 0.0);
        assert!((d[1] - 0.5).abs() < 1e-6, "{d:?}");
    }

    #[test]
    fn top_n_picks_highest() {
        assert_eq!(top_n(vec!['a', 'b', 'c', 'd'], &[0.1, 0.9, 0.5, 0.7], 2), vec!['b', 'd']);
    }
}

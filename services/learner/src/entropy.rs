//! PEBBLE's unsupervised pre-training reward: a particle-based estimate of
//! state entropy, the distance from each state of a batch to its k-th
//! nearest neighbour among all stored states, divided by a running standard
//! deviation of those distances.

use candle_core::Result;
use rayon::prelude::*;
use roved_nn::fused::{matmul, View};

/// Distance from each row of `batch` (`n x d`) to its k-th nearest
/// neighbour among the rows of `all` (`m x d`). As in B-Pref, the point
/// itself is among `all` (distance 0), so this is the `(k+1)`-th smallest
/// distance. Requires `m > k`.
pub fn knn_distances(batch: &[f32], all: &[f32], d: usize, k: usize) -> Result<Vec<f32>> {
    let (n, m) = (batch.len() / d, all.len() / d);
    assert!(m > k, "need more than k={k} stored states, have {m}");
    // |x - y|^2 = |x|^2 + |y|^2 - 2 x.y: one matrix product, then each
    // row's k-th smallest, rows in parallel.
    let sq = |r: &[f32]| r.iter().map(|x| x * x).sum::<f32>();
    let all_sq: Vec<f32> = all.chunks_exact(d).map(sq).collect();
    let mut d2 = vec![0.0f32; n * m];
    matmul(n, m, d, &mut d2, View::rows(batch, d), View::transposed(all, d), false, |_, _| {});
    Ok(d2
        .par_chunks_mut(m)
        .zip(batch.par_chunks(d))
        .map(|(row, x)| {
            let x_sq = sq(x);
            for (v, a) in row.iter_mut().zip(&all_sq) {
                *v = x_sq + a - 2.0 * *v;
            }
            let (_, kth, _) = row.select_nth_unstable_by(k, |x, y| x.total_cmp(y));
            kth.max(0.0).sqrt()
        })
        .collect())
}

/// Running mean and variance merged batch by batch (Chan et al.), as
/// B-Pref's `TorchRunningMeanStd` (initial count 1e-4).
#[derive(Debug, Clone)]
pub struct RunningMeanStd {
    pub mean: f64,
    pub var: f64,
    pub count: f64,
}

impl Default for RunningMeanStd {
    fn default() -> Self {
        RunningMeanStd { mean: 0.0, var: 1.0, count: 1e-4 }
    }
}

impl RunningMeanStd {
    pub fn update(&mut self, xs: &[f32]) {
        let n = xs.len() as f64;
        if n == 0.0 {
            return;
        }
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        let delta = mean - self.mean;
        let total = self.count + n;
        let m2 = self.var * self.count + var * n + delta * delta * self.count * n / total;
        self.mean += delta * n / total;
        self.var = m2 / total;
        self.count = total;
    }

    pub fn std(&self) -> f64 {
        self.var.sqrt()
    }
}

/// The intrinsic reward of a batch: k-NN distances / running std (the stats
/// are updated with this batch first, as B-Pref does).
pub fn intrinsic_reward(obs: &[f32], all: &[f32], d: usize, k: usize, stats: &mut RunningMeanStd) -> Result<Vec<f32>> {
    let dist = knn_distances(obs, all, d, k)?;
    stats.update(&dist);
    let std = stats.std().max(1e-8) as f32;
    Ok(dist.into_iter().map(|x| x / std).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_by_hand() {
        // Points on a line at 0, 1, 3, 6, 10 (d = 1).
        let all = [0.0f32, 1.0, 3.0, 6.0, 10.0];
        // k = 1: nearest other point.
        let got = knn_distances(&[0.0, 3.0, 10.0], &all, 1, 1).unwrap();
        assert_eq!(got, vec![1.0, 2.0, 4.0]);
        // k = 2: second nearest other point.
        let got = knn_distances(&[0.0, 3.0], &all, 1, 2).unwrap();
        assert_eq!(got, vec![3.0, 3.0]);
        // d = 2: 3-4-5 triangle.
        let got = knn_distances(&[0.0, 0.0], &[0.0, 0.0, 3.0, 4.0, 30.0, 40.0], 2, 1).unwrap();
        assert!((got[0] - 5.0).abs() < 1e-5);
    }

    #[test]
    fn running_stats_match_the_whole_sample() {
        let xs: Vec<f32> = (0..100).map(|i| ((i * 37) % 17) as f32).collect();
        let mut s = RunningMeanStd::default();
        for c in xs.chunks(7) {
            s.update(c);
        }
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / 100.0;
        let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / 100.0;
        assert!((s.mean - mean).abs() < 1e-3, "{} {mean}", s.mean);
        assert!((s.var - var).abs() < 1e-2, "{} {var}", s.var);
    }
}

//! The VLE report's measures, plain functions:
//! Spearman's rank correlation of VLE reward with time along expert
//! trajectories, and the agreement of VLE preference labels (Eq. 4) with
//! the scripted `oracle` teacher on segment pairs.

use rand::Rng;

/// Ranks with ties given their mean rank (1-based).
fn ranks(v: &[f32]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && v[idx[j + 1]] == v[idx[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for k in i..=j {
            r[idx[k]] = mean;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rho: Pearson correlation of the ranks. NaN if either side
/// is constant or shorter than 2.
pub fn spearman(x: &[f32], y: &[f32]) -> f64 {
    assert_eq!(x.len(), y.len());
    let (rx, ry) = (ranks(x), ranks(y));
    let n = rx.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    cov / (vx * vy).sqrt()
}

/// A segment: `len` steps of episode `episode` from step `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Seg {
    pub episode: usize,
    pub start: usize,
    pub len: usize,
}

/// `n` pairs of segments of `len` steps, each from a uniformly drawn
/// episode (of `lengths[e]` steps, at least `len`) at a uniform start.
pub fn segment_pairs(lengths: &[usize], len: usize, n: usize, rng: &mut impl Rng) -> Vec<(Seg, Seg)> {
    let ok: Vec<usize> = (0..lengths.len()).filter(|&e| lengths[e] >= len).collect();
    assert!(!ok.is_empty(), "no episode of {len} steps");
    let mut seg = || {
        let e = ok[rng.gen_range(0..ok.len())];
        Seg { episode: e, start: rng.gen_range(0..=lengths[e] - len), len }
    };
    (0..n).map(|_| (seg(), seg())).collect()
}

/// How often the VLE's label agrees with the oracle's, on pairs where the
/// oracle is not indifferent. `gt[e][s]` and `vle[e][s]` are the per-step
/// ground-truth and VLE rewards. Returns (agreement, pairs counted).
pub fn label_agreement(pairs: &[(Seg, Seg)], gt: &[Vec<f32>], vle: &[Vec<f32>]) -> (f64, usize) {
    let sum = |r: &[Vec<f32>], s: &Seg| -> f64 { r[s.episode][s.start..s.start + s.len].iter().map(|&x| x as f64).sum() };
    let (mut agree, mut counted) = (0usize, 0usize);
    for (a, b) in pairs {
        // The B-Pref oracle (rational, no skip, no equal band) prefers the
        // larger return; Eq. 4 labels by the larger VLE return.
        let oracle = sum(gt, b) - sum(gt, a);
        if oracle == 0.0 {
            continue;
        }
        let l = roved_pref::vle::label(&vle[a.episode][a.start..a.start + a.len], &vle[b.episode][b.start..b.start + b.len]);
        counted += 1;
        if (l == 1.0 && oracle > 0.0) || (l == 0.0 && oracle < 0.0) {
            agree += 1;
        }
    }
    (agree as f64 / counted.max(1) as f64, counted)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn spearman_by_hand() {
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[10.0, 20.0, 30.0, 40.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0], &[3.0, 1.0, 0.5]) + 1.0).abs() < 1e-12);
        // Monotone but not linear: still 1.
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 8.0, 27.0, 1000.0]) - 1.0).abs() < 1e-12);
        // Ties: ranks of [1, 2, 2, 3] are [1, 2.5, 2.5, 4]; rho with [1,2,3,4] = 0.9486833.
        assert!((spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]) - 0.948_683_298).abs() < 1e-6);
        assert!(spearman(&[1.0, 1.0], &[1.0, 2.0]).is_nan());
    }

    #[test]
    fn agreement_counts_only_decided_pairs() {
        let gt = vec![vec![1.0, 1.0, 5.0, 5.0], vec![0.0; 4]];
        let vle = vec![vec![0.1, 0.1, 0.9, 0.9], vec![0.5; 4]];
        let s = |episode, start| Seg { episode, start, len: 2 };
        let pairs = [
            (s(0, 0), s(0, 2)), // oracle right, vle right: agree
            (s(0, 2), s(1, 0)), // oracle left (10 > 0), vle left (1.8 > 1.0): agree
            (s(0, 0), s(1, 0)), // oracle left (2 > 0), vle right (0.2 < 1.0): disagree
            (s(1, 0), s(1, 2)), // oracle indifferent: not counted
        ];
        let (a, n) = label_agreement(&pairs, &gt, &vle);
        assert_eq!(n, 3);
        assert!((a - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn segments_fit_their_episodes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let pairs = segment_pairs(&[500, 30, 120], 50, 200, &mut rng);
        for (a, b) in pairs {
            for s in [a, b] {
                assert_ne!(s.episode, 1, "too short");
                assert!(s.start + 50 <= [500, 30, 120][s.episode]);
            }
        }
    }
}

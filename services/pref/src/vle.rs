//! The VLE as a source of rewards and labels (paper Eq. 3-5).

/// Eq. 3 (Eq. 5 when the embeddings are adapted):
/// `r_t = <e_l, e_t> / (|e_l| |e_t|)` for each frame embedding `e_t` (rows
/// of `frames`, `n x d`) against the task sentence's embedding `text`
/// (`d`). Returns `None` when `frames` is not a whole number of rows of
/// `text.len()`; a zero vector counts as norm 1e-12 (reward 0).
pub fn rewards(frames: &[f32], text: &[f32]) -> Option<Vec<f32>> {
    let d = text.len();
    if d == 0 || !frames.len().is_multiple_of(d) {
        return None;
    }
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    let tn = norm(text);
    Some(frames.chunks_exact(d).map(|f| f.iter().zip(text).map(|(a, b)| a * b).sum::<f32>() / (norm(f) * tn)).collect())
}

/// Eq. 4: the VLE's label y(1) of a pair from the per-frame rewards of its
/// two segments, through their returns `R_i = sum_t r_t`: 1 if `R1 > R0`,
/// 0 if `R1 < R0`, 0.5 otherwise.
pub fn label(left: &[f32], right: &[f32]) -> f32 {
    let (r0, r1): (f32, f32) = (left.iter().sum(), right.iter().sum());
    if r1 > r0 {
        1.0
    } else if r1 < r0 {
        0.0
    } else {
        0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_rewards_by_hand() {
        // text (1, 0); frames (2, 0) -> 1, (0, 3) -> 0, (-1, 1) -> -1/sqrt 2.
        let r = rewards(&[2.0, 0.0, 0.0, 3.0, -1.0, 1.0], &[1.0, 0.0]).unwrap();
        assert!((r[0] - 1.0).abs() < 1e-6 && r[1].abs() < 1e-6 && (r[2] + 0.5f32.sqrt()).abs() < 1e-6, "{r:?}");
        // Scale-free in the text embedding too.
        assert_eq!(rewards(&[2.0, 0.0], &[5.0, 0.0]), Some(vec![1.0]));
        // A zero frame has reward 0, not NaN.
        assert_eq!(rewards(&[0.0, 0.0], &[1.0, 0.0]), Some(vec![0.0]));
    }

    #[test]
    fn misshapen_embeddings_are_refused() {
        assert_eq!(rewards(&[1.0, 2.0, 3.0], &[1.0, 0.0]), None);
        assert_eq!(rewards(&[1.0], &[]), None);
    }

    #[test]
    fn labels_follow_the_segment_returns() {
        assert_eq!(label(&[0.1, 0.2], &[0.3, 0.1]), 1.0);
        assert_eq!(label(&[0.3, 0.2], &[0.3, 0.1]), 0.0);
        assert_eq!(label(&[0.25, 0.25], &[0.5, 0.0]), 0.5);
    }
}

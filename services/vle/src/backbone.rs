//! The backbone interface (frozen F_I and F_L of paper Eq. 3) and the VLE
//! reward and preference label computed from it (Eq. 3 and 4).

use candle_core::{Result, Tensor};

/// A frozen vision-language embedding model.
pub trait Backbone {
    /// Size of the embeddings.
    fn embed_dim(&self) -> usize;
    /// Side of the square images the image tower takes.
    fn image_size(&self) -> usize;
    /// F_I: L2-normalised embeddings `[n, d]` of preprocessed images
    /// `[n, 3, size, size]` ([`crate::preprocess::clip_pixels`]).
    fn embed_images(&self, pixels: &Tensor) -> Result<Tensor>;
    /// F_L: L2-normalised embeddings `[n, d]` of token ids `[n, 77]` (u32,
    /// [`crate::ClipTokenizer::tokenize`]).
    fn embed_texts(&self, ids: &Tensor) -> Result<Tensor>;
}

impl Backbone for crate::HfClip {
    fn embed_dim(&self) -> usize {
        crate::HfClip::embed_dim(self)
    }
    fn image_size(&self) -> usize {
        crate::HfClip::image_size(self)
    }
    fn embed_images(&self, pixels: &Tensor) -> Result<Tensor> {
        crate::HfClip::embed_images(self, pixels)
    }
    fn embed_texts(&self, ids: &Tensor) -> Result<Tensor> {
        crate::HfClip::embed_texts(self, ids)
    }
}

impl Backbone for crate::rn50::ClipResNet {
    fn embed_dim(&self) -> usize {
        self.text.embed_dim()
    }
    fn image_size(&self) -> usize {
        self.visual.image_size()
    }
    fn embed_images(&self, pixels: &Tensor) -> Result<Tensor> {
        self.visual.embed_images(pixels)
    }
    fn embed_texts(&self, ids: &Tensor) -> Result<Tensor> {
        self.text.embed_texts(ids)
    }
}

/// Eq. 3: `r_t = <F_L(l), F_I(o_t)> / (|F_L(l)| |F_I(o_t)|)` for each frame
/// embedding (rows of `frames`, `n x d`) against the task sentence's `text`.
pub fn vle_rewards(frames: &[f32], text: &[f32]) -> Vec<f32> {
    let d = text.len();
    assert!(d > 0 && frames.len() % d == 0, "frame embeddings are not n x {d}");
    let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    let tn = norm(text);
    frames.chunks_exact(d).map(|f| f.iter().zip(text).map(|(a, b)| a * b).sum::<f32>() / (norm(f) * tn)).collect()
}

/// Eq. 4: the VLE's label of a pair from its segment returns `R_i = sum_t
/// r_t`: y(1) (the mass on sigma_1) is 1 if `R_1 > R_0`, 0 if `R_1 < R_0`,
/// 0.5 otherwise.
pub fn vle_label(left: &[f32], right: &[f32]) -> f32 {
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
        let r = vle_rewards(&[2.0, 0.0, 0.0, 3.0, -1.0, 1.0], &[1.0, 0.0]);
        assert!((r[0] - 1.0).abs() < 1e-6 && r[1].abs() < 1e-6 && (r[2] + 0.5f32.sqrt()).abs() < 1e-6, "{r:?}");
        // Scale-free in the text embedding too.
        assert_eq!(vle_rewards(&[2.0, 0.0], &[5.0, 0.0]), vec![1.0]);
    }

    #[test]
    fn labels_follow_the_segment_returns() {
        assert_eq!(vle_label(&[0.1, 0.2], &[0.3, 0.1]), 1.0);
        assert_eq!(vle_label(&[0.3, 0.2], &[0.3, 0.1]), 0.0);
        assert_eq!(vle_label(&[0.25, 0.25], &[0.5, 0.0]), 0.5);
    }
}

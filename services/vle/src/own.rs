//! roved's own VLE, trained here by `roved vle pretrain` (see
//! [`crate::pretrain`]) because no CLIP-like weights can be downloaded:
//!
//! - F_I: a small CNN on 64 x 64 frames (four 2 x 2 stride-2 convolutions
//!   with ReLU, two linear layers), sized so that rendering, not embedding,
//!   is the cost. A 2 x 2 stride-2 convolution sees each input pixel once,
//!   so it is computed exactly as a matrix product on 2 x 2 patches (fast
//!   forward and backward in candle, whose CPU transposed convolution is
//!   slow);
//! - F_L: the pretrained all-MiniLM-L6-v2 sentence encoder, frozen, with a
//!   learned linear projection into the same space.
//!
//! Both are L2-normalised, so Eq. 3's cosine is a dot product. The trained
//! weights (CNN + projection) are one safetensors file; MiniLM comes from
//! the venv.

use crate::backbone::Backbone;
use crate::minilm::SentenceEncoder;
use crate::preprocess::{resize_bicubic, Rgb8};
use crate::BackboneError;
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Linear, VarBuilder, VarMap};
use std::path::Path;

/// Side of the frames the image tower takes.
pub const IMAGE_SIZE: usize = 64;
/// Size of the embeddings.
pub const EMBED_DIM: usize = 128;
/// Output channels of the four 2 x 2 stride-2 convolutions
/// (64 -> 32 -> 16 -> 8 -> 4 pixels a side).
const CHANNELS: [usize; 4] = [32, 64, 128, 128];
const HIDDEN: usize = 256;
/// all-MiniLM-L6-v2's width.
pub const TEXT_DIM: usize = 384;

/// A 2 x 2 stride-2 convolution, weights in the usual `[out, in, 2, 2]`
/// layout, on channels-last maps `[n, h, w, in]` -> `[n, h/2, w/2, out]`.
struct PatchConv {
    /// `[in * 4, out]`: the weight flattened as (in, ky, kx), transposed.
    w: Tensor,
    b: Tensor,
}

impl PatchConv {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        // PyTorch's Conv2d default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        let bound = 1.0 / ((cin * 4) as f64).sqrt();
        let init = candle_nn::Init::Uniform { lo: -bound, up: bound };
        let w = vb.get_with_hints((cout, cin, 2, 2), "weight", init)?;
        let b = vb.get_with_hints(cout, "bias", init)?;
        Ok(PatchConv { w: w.reshape((cout, cin * 4))?.t()?, b })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, h, w, c) = x.dims4()?;
        // [n, h/2, 2, w/2, 2, c] -> [n, h/2, w/2, c, 2, 2]: each output
        // pixel's patch, ordered as the weight's (in, ky, kx).
        let p = x.reshape((n, h / 2, 2, w / 2, 2, c))?.permute((0, 1, 3, 5, 2, 4))?.contiguous()?;
        let p = p.reshape((n * (h / 2) * (w / 2), c * 4))?;
        p.matmul(&self.w)?.broadcast_add(&self.b)?.reshape((n, h / 2, w / 2, ()))
    }
}

/// The image tower F_I (before normalisation).
pub struct ImageTower {
    convs: Vec<PatchConv>,
    fc1: Linear,
    fc2: Linear,
}

impl ImageTower {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let mut convs = Vec::new();
        let mut cin = 3;
        for (i, &c) in CHANNELS.iter().enumerate() {
            convs.push(PatchConv::new(cin, c, vb.pp(format!("conv{i}")))?);
            cin = c;
        }
        let side = IMAGE_SIZE >> CHANNELS.len();
        let fc1 = candle_nn::linear(cin * side * side, HIDDEN, vb.pp("fc1"))?;
        let fc2 = candle_nn::linear(HIDDEN, EMBED_DIM, vb.pp("fc2"))?;
        Ok(ImageTower { convs, fc1, fc2 })
    }

    /// Features `[n, EMBED_DIM]` of pixels `[n, 3, 64, 64]` ([`frame_pixels`]).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.permute((0, 2, 3, 1))?; // channels last
        for c in &self.convs {
            h = c.forward(&h)?.relu()?;
        }
        let h = self.fc1.forward(&h.flatten_from(1)?)?.relu()?;
        self.fc2.forward(&h)
    }
}

/// The tower's input, `n x 3 x 64 x 64` channel-major: frames resized to
/// 64 px if they are not, values `(pixel / 255 - 0.5) / 0.25`.
pub fn frame_pixels(frames: &[Rgb8]) -> Vec<f32> {
    let plane = IMAGE_SIZE * IMAGE_SIZE;
    let mut out = vec![0f32; frames.len() * 3 * plane];
    for (f, dst) in frames.iter().zip(out.chunks_exact_mut(3 * plane)) {
        let resized;
        let img = if (f.width, f.height) == (IMAGE_SIZE, IMAGE_SIZE) {
            f
        } else {
            resized = resize_bicubic(f, IMAGE_SIZE, IMAGE_SIZE);
            &resized
        };
        for (i, px) in img.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                dst[c * plane + i] = (px[c] as f32 / 255.0 - 0.5) / 0.25;
            }
        }
    }
    out
}

/// Row-wise L2 normalisation.
pub fn l2_normalise(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&x.sqr()?.sum_keepdim(1)?.sqrt()?.clamp(1e-8, f64::MAX)?)
}

/// The trainable parts: image tower and text projection, on one VarBuilder.
pub struct Trainable {
    pub image: ImageTower,
    pub text_proj: Linear,
}

impl Trainable {
    pub fn new(vb: VarBuilder) -> Result<Self> {
        Ok(Trainable { image: ImageTower::new(vb.pp("image"))?, text_proj: candle_nn::linear(TEXT_DIM, EMBED_DIM, vb.pp("text_proj"))? })
    }

    /// Normalised F_I of pixels `[n, 3, 64, 64]`.
    pub fn embed_pixels(&self, pixels: &Tensor) -> Result<Tensor> {
        l2_normalise(&self.image.forward(pixels)?)
    }

    /// Normalised F_L from MiniLM sentence embeddings `[n, 384]`.
    pub fn embed_text_features(&self, minilm: &Tensor) -> Result<Tensor> {
        l2_normalise(&self.text_proj.forward(minilm)?)
    }
}

/// The project's VLE, frozen, ready to embed.
pub struct RovedVle {
    parts: Trainable,
    text: SentenceEncoder,
    device: Device,
}

const FIX: &str = "expected the weights `roved vle pretrain` writes (image.conv0-3, image.fc1-2, text_proj); the repository ships them as services/vle/weights/roved-vle.safetensors";

impl RovedVle {
    /// Loads the trained weights from `weights` and MiniLM from `venv`.
    /// Every tensor is checked by name and shape first.
    pub fn load(weights: &Path, venv: &Path, device: &Device) -> std::result::Result<Self, BackboneError> {
        let bad = |m: String| BackboneError::layout(weights, m, FIX);
        if !weights.is_file() {
            return Err(bad("missing".into()));
        }
        let fresh = VarMap::new();
        Trainable::new(VarBuilder::from_varmap(&fresh, DType::F32, device))?;
        let file = candle_core::safetensors::load(weights, device).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        for (name, var) in fresh.data().lock().expect("varmap lock").iter() {
            let t = file.get(name).ok_or_else(|| bad(format!("lacks tensor {name} (shape {:?})", var.dims())))?;
            if t.dims() != var.dims() {
                return Err(bad(format!("tensor {name} has shape {:?}, expected {:?}", t.dims(), var.dims())));
            }
        }
        let parts = Trainable::new(VarBuilder::from_tensors(file, DType::F32, device))?;
        let text = SentenceEncoder::load(&SentenceEncoder::find_in_venv(venv)?, device)?;
        Ok(RovedVle { parts, text, device: device.clone() })
    }

    pub fn from_parts(parts: Trainable, text: SentenceEncoder, device: &Device) -> Self {
        RovedVle { parts, text, device: device.clone() }
    }
}

impl Backbone for RovedVle {
    fn name(&self) -> &'static str {
        "roved"
    }
    fn embed_dim(&self) -> usize {
        EMBED_DIM
    }
    fn image_size(&self) -> usize {
        IMAGE_SIZE
    }
    fn embed_frames(&self, frames: &[Rgb8]) -> Result<Vec<f32>> {
        if frames.is_empty() {
            return Ok(vec![]);
        }
        let x = Tensor::from_vec(frame_pixels(frames), (frames.len(), 3, IMAGE_SIZE, IMAGE_SIZE), &self.device)?;
        self.parts.embed_pixels(&x)?.flatten_all()?.to_vec1()
    }
    fn embed_sentences(&self, sentences: &[&str]) -> Result<Vec<f32>> {
        let m = self.text.embed(sentences)?;
        self.parts.embed_text_features(&m)?.flatten_all()?.to_vec1()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixels_are_channel_major_and_resized_to_64() {
        let mut data = vec![0u8; 64 * 64 * 3];
        data[0] = 255; // red of the first pixel
        data[3 * 65 + 2] = 128; // blue of pixel (1, 1)
        let p = frame_pixels(&[Rgb8 { width: 64, height: 64, data }]);
        assert_eq!(p.len(), 3 * 64 * 64);
        assert_eq!(p[0], 2.0);
        assert_eq!(p[64 * 64], -2.0);
        assert!((p[2 * 64 * 64 + 65] - (128.0 / 255.0 - 0.5) / 0.25).abs() < 1e-6);
        let big = Rgb8 { width: 96, height: 96, data: vec![51; 96 * 96 * 3] };
        let p = frame_pixels(&[big]);
        assert!(p.iter().all(|&v| (v - (0.2 - 0.5) / 0.25).abs() < 1e-6));
    }

    #[test]
    fn a_patch_conv_is_candles_2x2_stride_2_convolution() {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let pc = PatchConv::new(3, 5, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        let x = Tensor::randn(0f32, 1f32, (2, 3, 8, 6), &dev).unwrap();
        let w = vm.data().lock().unwrap()["weight"].as_tensor().clone();
        let b = vm.data().lock().unwrap()["bias"].as_tensor().clone();
        let cfg = candle_nn::Conv2dConfig { stride: 2, ..Default::default() };
        let want = candle_nn::Conv2d::new(w, Some(b), cfg).forward(&x).unwrap(); // n, 5, 4, 3
        let got = pc.forward(&x.permute((0, 2, 3, 1)).unwrap()).unwrap().permute((0, 3, 1, 2)).unwrap();
        let d: f32 = (got - want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(d < 1e-5, "{d}");
    }

    #[test]
    fn image_tower_shapes_and_unit_norm() {
        let vm = VarMap::new();
        let t = Trainable::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        let x = Tensor::randn(0f32, 1f32, (3, 3, 64, 64), &Device::Cpu).unwrap();
        let e = t.embed_pixels(&x).unwrap();
        assert_eq!(e.dims(), &[3, EMBED_DIM]);
        let norms: Vec<f32> = e.sqr().unwrap().sum(1).unwrap().to_vec1().unwrap();
        assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5), "{norms:?}");
    }

    #[test]
    fn loading_names_the_file_and_the_missing_tensor() {
        let dir = std::env::temp_dir().join(format!("roved-own-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let missing = dir.join("nothing.safetensors");
        let e = RovedVle::load(&missing, Path::new("/nonexistent"), &Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("nothing.safetensors") && e.contains("missing") && e.contains("roved vle pretrain"), "{e}");
        // A file without the text projection.
        let vm = VarMap::new();
        Trainable::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
        let partial = dir.join("partial.safetensors");
        let kept: std::collections::HashMap<String, Tensor> =
            vm.data().lock().unwrap().iter().filter(|(k, _)| !k.starts_with("text_proj")).map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        candle_core::safetensors::save(&kept, &partial).unwrap();
        let e = RovedVle::load(&partial, Path::new("/nonexistent"), &Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("partial.safetensors") && e.contains("lacks tensor text_proj"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

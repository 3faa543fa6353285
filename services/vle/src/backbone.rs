//! The backbone interface: the frozen F_I and F_L of paper Eq. 3 (the
//! reward and label computed from them are in `roved_pref::vle`).

use crate::preprocess::{clip_pixels, Rgb8};
use crate::{BackboneError, ClipTokenizer, HfClip};
use candle_core::{Device, Result, Tensor};
use std::path::{Path, PathBuf};

/// A frozen vision-language embedding model: F_I on frames, F_L on
/// sentences, both L2-normalised rows of `embed_dim` values.
pub trait Backbone: Send {
    /// The config name of the backbone (`vle.backbone`).
    fn name(&self) -> &'static str;
    /// Size of the embeddings.
    fn embed_dim(&self) -> usize;
    /// Side of the square frames the image tower takes; frames of another
    /// size are resized as the model's preprocessing does.
    fn image_size(&self) -> usize;
    /// F_I of upright RGB frames: `frames.len() x embed_dim`, row-major.
    fn embed_frames(&self, frames: &[Rgb8]) -> Result<Vec<f32>>;
    /// F_L of task sentences: `sentences.len() x embed_dim`, row-major.
    fn embed_sentences(&self, sentences: &[&str]) -> Result<Vec<f32>>;
}

enum ClipTowers {
    Vit(HfClip),
    Rn50(crate::rn50::ClipResNet),
}

/// A CLIP-family backbone (CLIP ViT-B/32, CLIP RN50, LIV, DecisionNCE):
/// CLIP's preprocessing (resize, centre crop, mean/std) and tokenizer.
pub struct Clip {
    towers: ClipTowers,
    tokenizer: ClipTokenizer,
    device: Device,
}

impl Clip {
    /// A Hugging Face CLIP ViT directory ([`HfClip::load`]).
    pub fn vit(dir: &Path, device: &Device) -> std::result::Result<Self, BackboneError> {
        Self::with(ClipTowers::Vit(HfClip::load(dir, device)?), device)
    }

    /// An RN50-kind checkpoint converted by `convert_checkpoint.py`.
    pub fn rn50(file: &Path, device: &Device) -> std::result::Result<Self, BackboneError> {
        use crate::rn50::{ClipResNet, ResNetConfig, TextConfig};
        Self::with(ClipTowers::Rn50(ClipResNet::load(file, &ResNetConfig::rn50(), &TextConfig::rn50(), device)?), device)
    }

    /// A loaded RN50-kind model (any size).
    pub fn from_rn50(model: crate::rn50::ClipResNet, device: &Device) -> std::result::Result<Self, BackboneError> {
        Self::with(ClipTowers::Rn50(model), device)
    }

    /// A loaded Hugging Face CLIP ViT.
    pub fn from_vit(model: HfClip, device: &Device) -> std::result::Result<Self, BackboneError> {
        Self::with(ClipTowers::Vit(model), device)
    }

    fn with(towers: ClipTowers, device: &Device) -> std::result::Result<Self, BackboneError> {
        let tokenizer = ClipTokenizer::bundled().map_err(|e| BackboneError::Layout { path: "<bundled CLIP merges>".into(), message: e.to_string() })?;
        Ok(Clip { towers, tokenizer, device: device.clone() })
    }
}

impl Backbone for Clip {
    fn name(&self) -> &'static str {
        match self.towers {
            ClipTowers::Vit(_) => "clip-vit-b32",
            ClipTowers::Rn50(_) => "clip-rn50",
        }
    }
    fn embed_dim(&self) -> usize {
        match &self.towers {
            ClipTowers::Vit(m) => m.embed_dim(),
            ClipTowers::Rn50(m) => m.text.embed_dim(),
        }
    }
    fn image_size(&self) -> usize {
        match &self.towers {
            ClipTowers::Vit(m) => m.image_size(),
            ClipTowers::Rn50(m) => m.visual.image_size(),
        }
    }
    fn embed_frames(&self, frames: &[Rgb8]) -> Result<Vec<f32>> {
        let size = self.image_size();
        let px: Vec<f32> = frames.iter().flat_map(|f| clip_pixels(f, size)).collect();
        let pixels = Tensor::from_vec(px, (frames.len(), 3, size, size), &self.device)?;
        let e = match &self.towers {
            ClipTowers::Vit(m) => m.embed_images(&pixels)?,
            ClipTowers::Rn50(m) => m.visual.embed_images(&pixels)?,
        };
        e.flatten_all()?.to_vec1()
    }
    fn embed_sentences(&self, sentences: &[&str]) -> Result<Vec<f32>> {
        let ids: Vec<u32> = sentences.iter().flat_map(|s| self.tokenizer.tokenize(s)).collect();
        let ids = Tensor::from_vec(ids, (sentences.len(), crate::CONTEXT_LENGTH), &self.device)?;
        let e = match &self.towers {
            ClipTowers::Vit(m) => m.embed_texts(&ids)?,
            ClipTowers::Rn50(m) => m.text.embed_texts(&ids)?,
        };
        e.flatten_all()?.to_vec1()
    }
}

/// A paper-size CLIP ViT-B/32 (or RN50) with random weights: the same
/// computation as the real model, for throughput measurements only.
pub fn random_clip(rn50: bool) -> Result<Box<dyn Backbone>> {
    let dev = Device::Cpu;
    let towers = if rn50 {
        use crate::rn50::{ClipResNet, ModifiedResNet, ResNetConfig, TextConfig, TextTransformer};
        let vm = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev);
        ClipTowers::Rn50(ClipResNet {
            visual: ModifiedResNet::new(vb.pp("visual"), &ResNetConfig::rn50())?,
            text: TextTransformer::new(vb, &TextConfig::rn50())?,
        })
    } else {
        ClipTowers::Vit(HfClip::random(candle_transformers::models::clip::ClipConfig::vit_base_patch32(), &dev)?)
    };
    Clip::with(towers, &dev).map(|c| Box::new(c) as Box<dyn Backbone>).map_err(|e| candle_core::Error::Msg(e.to_string()))
}

/// Which backbone to load and from where (the labeller's `vle` config).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BackboneSpec {
    /// The project's own VLE: its weights file and the venv that has
    /// all-MiniLM-L6-v2.
    Roved {
        weights: PathBuf,
        venv: PathBuf,
    },
    ClipVitB32 {
        dir: PathBuf,
    },
    ClipRn50 {
        file: PathBuf,
    },
}

impl BackboneSpec {
    /// The backbone a `vle.backbone` name (`roved`, `clip-vit-b32`,
    /// `clip-rn50`) and `vle.weights` path stand for; `venv` holds the own
    /// VLE's text model. `None` for an unknown name.
    pub fn named(name: &str, weights: &Path, venv: &Path) -> Option<Self> {
        let path = weights.to_path_buf();
        Some(match name {
            "roved" => BackboneSpec::Roved { weights: path, venv: venv.to_path_buf() },
            "clip-vit-b32" => BackboneSpec::ClipVitB32 { dir: path },
            "clip-rn50" => BackboneSpec::ClipRn50 { file: path },
            _ => return None,
        })
    }
}

/// Loads a backbone on the CPU; missing or mismatched weights are a
/// [`BackboneError`] naming the file, the layout expected and the fix.
pub fn load(spec: &BackboneSpec) -> std::result::Result<Box<dyn Backbone>, BackboneError> {
    let dev = Device::Cpu;
    Ok(match spec {
        BackboneSpec::Roved { weights, venv } => Box::new(crate::own::RovedVle::load(weights, venv, &dev)?),
        BackboneSpec::ClipVitB32 { dir } => Box::new(Clip::vit(dir, &dev)?),
        BackboneSpec::ClipRn50 { file } => Box::new(Clip::rn50(file, &dev)?),
    })
}

/// The size of the embeddings a backbone makes, known without loading its
/// weights: the own VLE's and RN50's are fixed; a CLIP ViT directory's
/// `config.json` declares its projection size (a missing or unreadable one
/// is the [`BackboneError`] the labeller would stop with).
pub fn embed_dim(spec: &BackboneSpec) -> std::result::Result<usize, BackboneError> {
    Ok(match spec {
        BackboneSpec::Roved { .. } => crate::own::EMBED_DIM,
        BackboneSpec::ClipVitB32 { dir } => crate::clip::projection_dim(dir)?,
        BackboneSpec::ClipRn50 { .. } => crate::rn50::TextConfig::rn50().embed_dim,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_config_name_has_a_spec_and_a_known_size_of_fixed_backbones() {
        let (w, v) = (Path::new("w"), Path::new("v"));
        for name in ["roved", "clip-vit-b32", "clip-rn50"] {
            assert!(BackboneSpec::named(name, w, v).is_some(), "{name}");
        }
        assert_eq!(BackboneSpec::named("clip-vit-l14", w, v), None);
        assert_eq!(embed_dim(&BackboneSpec::named("roved", w, v).unwrap()).unwrap(), 128);
        assert_eq!(embed_dim(&BackboneSpec::named("clip-rn50", w, v).unwrap()).unwrap(), 1024);
        let e = embed_dim(&BackboneSpec::named("clip-vit-b32", Path::new("/nonexistent/clip"), v).unwrap()).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/clip/config.json"), "{e}");
    }
}

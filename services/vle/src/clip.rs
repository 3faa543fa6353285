//! CLIP ViT in the Hugging Face layout (e.g. `openai/clip-vit-base-patch32`):
//! the frozen image tower F_I and text tower F_L of paper Eq. 3, on
//! candle-transformers' CLIP model.
//!
//! [`HfClip::load`] reads a checkpoint directory (`config.json` +
//! `model.safetensors`) and checks, before building the model, that every
//! tensor the config calls for is there with its shape: candle's model
//! would otherwise fill a missing class embedding with random numbers.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::clip::{self, text_model, vision_model, ClipConfig, ClipModel};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BackboneError {
    /// The weights are missing or not in the layout the backbone reads;
    /// the message says which layout and how to convert.
    #[error("{path}: {message}")]
    Layout { path: String, message: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl BackboneError {
    /// `path: message; fix` — what is wrong with the weights and what to do.
    pub(crate) fn layout(path: &Path, message: impl std::fmt::Display, fix: &str) -> Self {
        BackboneError::Layout { path: path.display().to_string(), message: format!("{message}; {fix}") }
    }
}

const FIX: &str = "expected a Hugging Face CLIP checkpoint directory: config.json and model.safetensors (as `CLIPModel.save_pretrained(dir, safe_serialization=True)` writes them, e.g. openai/clip-vit-base-patch32); convert a pytorch_model.bin with safetensors.torch.save_file(torch.load(...), \"model.safetensors\")";

fn layout(path: &Path, message: impl std::fmt::Display) -> BackboneError {
    BackboneError::layout(path, message, FIX)
}

/// A frozen CLIP: L2-normalised image and text embeddings.
pub struct HfClip {
    model: ClipModel,
    config: ClipConfig,
}

/// The embedding size `dir/config.json` declares (the image projection's).
pub fn projection_dim(dir: &Path) -> Result<usize, BackboneError> {
    Ok(read_config(&dir.join("config.json"))?.vision_config.projection_dim)
}

/// `config.json`'s sections, with the fields roved's CLIP reads.
fn read_config(path: &Path) -> Result<ClipConfig, BackboneError> {
    let text = std::fs::read_to_string(path).map_err(|e| layout(path, format!("cannot read it: {e}")))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| layout(path, format!("not JSON: {e}")))?;
    let field = |section: &str, key: &str| -> Result<usize, BackboneError> {
        v[section][key].as_u64().or_else(|| v[key].as_u64()).map(|x| x as usize).ok_or_else(|| layout(path, format!("no {section}.{key}")))
    };
    for section in ["text_config", "vision_config"] {
        match v[section]["hidden_act"].as_str() {
            None | Some("quick_gelu") => {}
            Some(other) => return Err(layout(path, format!("{section}.hidden_act is {other:?}; this CLIP supports quick_gelu"))),
        }
    }
    let text_config = text_model::ClipTextConfig {
        vocab_size: field("text_config", "vocab_size")?,
        embed_dim: field("text_config", "hidden_size")?,
        activation: text_model::Activation::QuickGelu,
        intermediate_size: field("text_config", "intermediate_size")?,
        max_position_embeddings: field("text_config", "max_position_embeddings")?,
        pad_with: None,
        num_hidden_layers: field("text_config", "num_hidden_layers")?,
        num_attention_heads: field("text_config", "num_attention_heads")?,
        projection_dim: field("text_config", "projection_dim")?,
    };
    let vision_config = vision_model::ClipVisionConfig {
        embed_dim: field("vision_config", "hidden_size")?,
        activation: text_model::Activation::QuickGelu,
        intermediate_size: field("vision_config", "intermediate_size")?,
        num_hidden_layers: field("vision_config", "num_hidden_layers")?,
        num_attention_heads: field("vision_config", "num_attention_heads")?,
        projection_dim: field("vision_config", "projection_dim")?,
        num_channels: v["vision_config"]["num_channels"].as_u64().unwrap_or(3) as usize,
        image_size: field("vision_config", "image_size")?,
        patch_size: field("vision_config", "patch_size")?,
    };
    let image_size = vision_config.image_size;
    Ok(ClipConfig { text_config, vision_config, logit_scale_init_value: 2.6592, image_size })
}

/// Every tensor the model reads, with its shape.
fn expected_tensors(c: &ClipConfig) -> Vec<(String, Vec<usize>)> {
    let (t, vc) = (&c.text_config, &c.vision_config);
    let mut out: Vec<(String, Vec<usize>)> = Vec::new();
    let mut encoder = |prefix: &str, layers: usize, d: usize, ff: usize| {
        for i in 0..layers {
            let p = format!("{prefix}.encoder.layers.{i}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                out.push((format!("{p}.self_attn.{proj}.weight"), vec![d, d]));
                out.push((format!("{p}.self_attn.{proj}.bias"), vec![d]));
            }
            for ln in ["layer_norm1", "layer_norm2"] {
                out.push((format!("{p}.{ln}.weight"), vec![d]));
                out.push((format!("{p}.{ln}.bias"), vec![d]));
            }
            out.push((format!("{p}.mlp.fc1.weight"), vec![ff, d]));
            out.push((format!("{p}.mlp.fc1.bias"), vec![ff]));
            out.push((format!("{p}.mlp.fc2.weight"), vec![d, ff]));
            out.push((format!("{p}.mlp.fc2.bias"), vec![d]));
        }
    };
    encoder("text_model", t.num_hidden_layers, t.embed_dim, t.intermediate_size);
    encoder("vision_model", vc.num_hidden_layers, vc.embed_dim, vc.intermediate_size);
    let (d, e) = (t.embed_dim, vc.embed_dim);
    let positions = (vc.image_size / vc.patch_size).pow(2) + 1;
    out.extend([
        ("text_model.embeddings.token_embedding.weight".to_string(), vec![t.vocab_size, d]),
        ("text_model.embeddings.position_embedding.weight".into(), vec![t.max_position_embeddings, d]),
        ("text_model.final_layer_norm.weight".into(), vec![d]),
        ("text_model.final_layer_norm.bias".into(), vec![d]),
        ("text_projection.weight".into(), vec![t.projection_dim, d]),
        ("vision_model.embeddings.class_embedding".into(), vec![e]),
        ("vision_model.embeddings.patch_embedding.weight".into(), vec![e, vc.num_channels, vc.patch_size, vc.patch_size]),
        ("vision_model.embeddings.position_embedding.weight".into(), vec![positions, e]),
        ("vision_model.pre_layrnorm.weight".into(), vec![e]),
        ("vision_model.pre_layrnorm.bias".into(), vec![e]),
        ("vision_model.post_layernorm.weight".into(), vec![e]),
        ("vision_model.post_layernorm.bias".into(), vec![e]),
        ("visual_projection.weight".into(), vec![vc.projection_dim, e]),
    ]);
    out
}

impl HfClip {
    /// Loads `dir/config.json` and `dir/model.safetensors`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, BackboneError> {
        let config = read_config(&dir.join("config.json"))?;
        let weights: PathBuf = dir.join("model.safetensors");
        if !weights.exists() {
            return Err(layout(&weights, "missing"));
        }
        // SAFETY: the file is only read, and not expected to change while loaded.
        let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(&weights) }.map_err(|e| layout(&weights, format!("not a safetensors file: {e}")))?;
        for (name, shape) in expected_tensors(&config) {
            let view = st.get(&name).map_err(|_| layout(&weights, format!("lacks tensor {name} (shape {shape:?})")))?;
            if view.shape() != shape.as_slice() {
                return Err(layout(&weights, format!("tensor {name} has shape {:?}, config.json implies {shape:?}", view.shape())));
            }
        }
        // SAFETY: as above.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, device)? };
        let model = ClipModel::new(vb, &config)?;
        Ok(HfClip { model, config })
    }

    /// A model of `config` with random weights (for speed measurements).
    pub fn random(config: ClipConfig, device: &Device) -> candle_core::Result<Self> {
        let vm = candle_nn::VarMap::new();
        let model = ClipModel::new(VarBuilder::from_varmap(&vm, DType::F32, device), &config)?;
        Ok(HfClip { model, config })
    }

    /// Embedding size (the projection's).
    #[allow(clippy::misnamed_getters)] // CLIP's embedding is the projection's output
    pub fn embed_dim(&self) -> usize {
        self.config.vision_config.projection_dim
    }

    /// Input side of the image tower, in pixels.
    pub fn image_size(&self) -> usize {
        self.config.image_size
    }

    /// F_I: L2-normalised embeddings `[n, d]` of preprocessed images
    /// `[n, 3, size, size]`.
    pub fn embed_images(&self, pixel_values: &Tensor) -> candle_core::Result<Tensor> {
        clip::div_l2_norm(&self.model.get_image_features(pixel_values)?)
    }

    /// F_L: L2-normalised embeddings `[n, d]` of token ids `[n, 77]` (the
    /// end token must be the largest id of each row, as CLIP's is).
    pub fn embed_texts(&self, ids: &Tensor) -> candle_core::Result<Tensor> {
        clip::div_l2_norm(&self.model.get_text_features(ids)?)
    }
}

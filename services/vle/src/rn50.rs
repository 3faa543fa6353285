//! CLIP's modified ResNet image tower (Radford et al. 2021), the backbone
//! of CLIP RN50 and of LIV and DecisionNCE (paper Sec. V-A): a 3-convolution
//! stem with average pooling, bottleneck blocks that downsample by average
//! pooling (anti-aliased), and attention pooling (the mean feature as the
//! query over all positions) into the embedding. Weights in OpenAI CLIP's
//! layout (`visual.conv1.weight`, `visual.layer1.0.bn1.running_var`,
//! `visual.attnpool.q_proj.weight`, ...); batch norms in inference mode.

use candle_core::{Module, ModuleT, Result, Tensor, D};
use candle_nn::{BatchNorm, Conv2d, Conv2dConfig, Linear, VarBuilder};

/// The tower's shape. [`ResNetConfig::rn50`] is CLIP RN50's (and LIV's,
/// DecisionNCE's).
#[derive(Debug, Clone, PartialEq)]
pub struct ResNetConfig {
    /// Bottlenecks per stage.
    pub layers: [usize; 4],
    /// Stem width; stage `i` has `width * 2^i` planes (x4 out).
    pub width: usize,
    pub heads: usize,
    pub image_size: usize,
    pub output_dim: usize,
}

impl ResNetConfig {
    pub fn rn50() -> Self {
        ResNetConfig { layers: [3, 4, 6, 3], width: 64, heads: 32, image_size: 224, output_dim: 1024 }
    }
}

fn conv(vb: VarBuilder, cin: usize, cout: usize, k: usize, stride: usize, padding: usize) -> Result<Conv2d> {
    candle_nn::conv2d_no_bias(cin, cout, k, Conv2dConfig { stride, padding, ..Default::default() }, vb)
}

fn bn(vb: VarBuilder, c: usize) -> Result<BatchNorm> {
    candle_nn::batch_norm(c, 1e-5, vb)
}

/// Inference-mode batch norm (running statistics), then optional ReLU.
fn bn_act(x: &Tensor, bn: &BatchNorm, relu: bool) -> Result<Tensor> {
    let y = bn.forward_t(x, false)?;
    if relu {
        y.relu()
    } else {
        Ok(y)
    }
}

struct Bottleneck {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
    conv3: Conv2d,
    bn3: BatchNorm,
    stride: usize,
    downsample: Option<(Conv2d, BatchNorm)>,
}

impl Bottleneck {
    fn new(vb: VarBuilder, inplanes: usize, planes: usize, stride: usize) -> Result<Self> {
        let downsample = if stride > 1 || inplanes != planes * 4 {
            Some((conv(vb.pp("downsample.0"), inplanes, planes * 4, 1, 1, 0)?, bn(vb.pp("downsample.1"), planes * 4)?))
        } else {
            None
        };
        Ok(Bottleneck {
            conv1: conv(vb.pp("conv1"), inplanes, planes, 1, 1, 0)?,
            bn1: bn(vb.pp("bn1"), planes)?,
            conv2: conv(vb.pp("conv2"), planes, planes, 3, 1, 1)?,
            bn2: bn(vb.pp("bn2"), planes)?,
            conv3: conv(vb.pp("conv3"), planes, planes * 4, 1, 1, 0)?,
            bn3: bn(vb.pp("bn3"), planes * 4)?,
            stride,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let pool = |t: Tensor| if self.stride > 1 { t.avg_pool2d(self.stride) } else { Ok(t) };
        let out = bn_act(&self.conv1.forward(x)?, &self.bn1, true)?;
        let out = bn_act(&self.conv2.forward(&out)?, &self.bn2, true)?;
        let out = bn_act(&self.conv3.forward(&pool(out)?)?, &self.bn3, false)?;
        let identity = match &self.downsample {
            Some((c, b)) => bn_act(&c.forward(&pool(x.clone())?)?, b, false)?,
            None => x.clone(),
        };
        (out + identity)?.relu()
    }
}

/// The image tower: [`ModifiedResNet::embed_images`] gives F_I (Eq. 3).
pub struct ModifiedResNet {
    image_size: usize,
    stem: [(Conv2d, BatchNorm); 3],
    stages: Vec<Vec<Bottleneck>>,
    positional: Tensor,
    q: Linear,
    k: Linear,
    v: Linear,
    c: Linear,
    heads: usize,
}

impl ModifiedResNet {
    /// `vb` at the tower's prefix (`visual` in a CLIP state dict).
    pub fn new(vb: VarBuilder, cfg: &ResNetConfig) -> Result<Self> {
        let w = cfg.width;
        let stem = [
            (conv(vb.pp("conv1"), 3, w / 2, 3, 2, 1)?, bn(vb.pp("bn1"), w / 2)?),
            (conv(vb.pp("conv2"), w / 2, w / 2, 3, 1, 1)?, bn(vb.pp("bn2"), w / 2)?),
            (conv(vb.pp("conv3"), w / 2, w, 3, 1, 1)?, bn(vb.pp("bn3"), w)?),
        ];
        let mut inplanes = w;
        let mut stages = Vec::new();
        for (i, &blocks) in cfg.layers.iter().enumerate() {
            let planes = w << i;
            let stage = (0..blocks)
                .map(|b| {
                    let block = Bottleneck::new(vb.pp(format!("layer{}.{b}", i + 1)), inplanes, planes, if b == 0 && i > 0 { 2 } else { 1 });
                    inplanes = planes * 4;
                    block
                })
                .collect::<Result<Vec<_>>>()?;
            stages.push(stage);
        }
        let embed = w * 32;
        let grid = cfg.image_size / 32;
        let ap = vb.pp("attnpool");
        Ok(ModifiedResNet {
            image_size: cfg.image_size,
            stem,
            stages,
            positional: ap.get((grid * grid + 1, embed), "positional_embedding")?,
            q: candle_nn::linear(embed, embed, ap.pp("q_proj"))?,
            k: candle_nn::linear(embed, embed, ap.pp("k_proj"))?,
            v: candle_nn::linear(embed, embed, ap.pp("v_proj"))?,
            c: candle_nn::linear(embed, cfg.output_dim, ap.pp("c_proj"))?,
            heads: cfg.heads,
        })
    }

    pub fn image_size(&self) -> usize {
        self.image_size
    }

    /// Features `[n, output_dim]` of images `[n, 3, size, size]`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let mut x = pixels.clone();
        for (c, b) in &self.stem {
            x = bn_act(&c.forward(&x)?, b, true)?;
        }
        x = x.avg_pool2d(2)?;
        for stage in &self.stages {
            for block in stage {
                x = block.forward(&x)?;
            }
        }
        self.attention_pool(&x)
    }

    /// Positions as tokens, their mean prepended, positional embedding
    /// added; the mean token attends over all tokens (multi-head, scaled
    /// dot product) and is projected.
    fn attention_pool(&self, x: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = x.dims4()?;
        let tokens = x.reshape((n, c, h * w))?.transpose(1, 2)?; // n, hw, c
        let tokens = Tensor::cat(&[&tokens.mean_keepdim(1)?, &tokens], 1)?.broadcast_add(&self.positional)?;
        let l = h * w + 1;
        let hd = c / self.heads;
        let split = |t: Tensor, len: usize| t.reshape((n, len, self.heads, hd))?.transpose(1, 2)?.contiguous();
        let q = split(self.q.forward(&tokens.narrow(1, 0, 1)?)?, 1)?; // n, heads, 1, hd
        let k = split(self.k.forward(&tokens)?, l)?;
        let v = split(self.v.forward(&tokens)?, l)?;
        let att = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (hd as f64).sqrt())?;
        let att = candle_nn::ops::softmax(&att, D::Minus1)?;
        let out = att.matmul(&v)?.transpose(1, 2)?.reshape((n, c))?;
        self.c.forward(&out)
    }

    /// F_I: L2-normalised embeddings `[n, output_dim]`.
    pub fn embed_images(&self, pixels: &Tensor) -> Result<Tensor> {
        candle_transformers::models::clip::div_l2_norm(&self.forward(pixels)?)
    }
}

/// OpenAI CLIP's text transformer (the text tower F_L of CLIP RN50, LIV and
/// DecisionNCE): token + position embeddings, pre-LN residual blocks with
/// causal multi-head attention and a quick-GELU MLP, final layer norm,
/// the feature at the largest token id (the end token) times
/// `text_projection`.
#[derive(Debug, Clone, PartialEq)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub context_length: usize,
    pub width: usize,
    pub heads: usize,
    pub layers: usize,
    pub embed_dim: usize,
}

impl TextConfig {
    pub fn rn50() -> Self {
        TextConfig { vocab_size: 49408, context_length: 77, width: 512, heads: 8, layers: 12, embed_dim: 1024 }
    }
}

struct Block {
    ln_1: candle_nn::LayerNorm,
    in_w: Tensor,
    in_b: Tensor,
    out_proj: Linear,
    ln_2: candle_nn::LayerNorm,
    c_fc: Linear,
    c_proj: Linear,
}

pub struct TextTransformer {
    embed_dim: usize,
    token_embedding: Tensor,
    positional: Tensor,
    blocks: Vec<Block>,
    ln_final: candle_nn::LayerNorm,
    projection: Tensor,
    heads: usize,
}

fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    x * candle_nn::ops::sigmoid(&(x * 1.702)?)?
}

impl TextTransformer {
    /// `vb` at the state dict's root (the text tower has no prefix).
    pub fn new(vb: VarBuilder, c: &TextConfig) -> Result<Self> {
        let w = c.width;
        let blocks = (0..c.layers)
            .map(|i| {
                let b = vb.pp(format!("transformer.resblocks.{i}"));
                Ok(Block {
                    ln_1: candle_nn::layer_norm(w, 1e-5, b.pp("ln_1"))?,
                    in_w: b.pp("attn").get((3 * w, w), "in_proj_weight")?,
                    in_b: b.pp("attn").get(3 * w, "in_proj_bias")?,
                    out_proj: candle_nn::linear(w, w, b.pp("attn.out_proj"))?,
                    ln_2: candle_nn::layer_norm(w, 1e-5, b.pp("ln_2"))?,
                    c_fc: candle_nn::linear(w, 4 * w, b.pp("mlp.c_fc"))?,
                    c_proj: candle_nn::linear(4 * w, w, b.pp("mlp.c_proj"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(TextTransformer {
            embed_dim: c.embed_dim,
            token_embedding: vb.get((c.vocab_size, w), "token_embedding.weight")?,
            positional: vb.get((c.context_length, w), "positional_embedding")?,
            blocks,
            ln_final: candle_nn::layer_norm(w, 1e-5, vb.pp("ln_final"))?,
            projection: vb.get((w, c.embed_dim), "text_projection")?,
            heads: c.heads,
        })
    }

    fn attention(&self, b: &Block, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (n, l, w) = x.dims3()?;
        let hd = w / self.heads;
        let qkv = x.broadcast_matmul(&b.in_w.t()?)?.broadcast_add(&b.in_b)?;
        let split = |i: usize| qkv.narrow(2, i * w, w)?.reshape((n, l, self.heads, hd))?.transpose(1, 2)?.contiguous();
        let (q, k, v) = (split(0)?, split(1)?, split(2)?);
        let att = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? / (hd as f64).sqrt())?.broadcast_add(mask)?;
        let out = candle_nn::ops::softmax(&att, D::Minus1)?.matmul(&v)?.transpose(1, 2)?.reshape((n, l, w))?;
        b.out_proj.forward(&out)
    }

    pub fn embed_dim(&self) -> usize {
        self.embed_dim
    }

    /// Features `[n, embed_dim]` of token ids `[n, context]` (u32).
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let (n, l) = ids.dims2()?;
        let mut x = self.token_embedding.embedding(&ids.flatten_all()?)?.reshape((n, l, ()))?.broadcast_add(&self.positional.narrow(0, 0, l)?)?;
        let mask: Vec<f32> = (0..l).flat_map(|i| (0..l).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
        let mask = Tensor::from_vec(mask, (l, l), x.device())?;
        for b in &self.blocks {
            x = (&x + self.attention(b, &b.ln_1.forward(&x)?, &mask)?)?;
            let h = b.c_proj.forward(&quick_gelu(&b.c_fc.forward(&b.ln_2.forward(&x)?)?)?)?;
            x = (x + h)?;
        }
        let x = self.ln_final.forward(&x)?;
        // The end token's position: the largest id of each row.
        let at: Vec<u32> = ids.argmax(D::Minus1)?.to_vec1()?;
        let rows = at.iter().enumerate().map(|(i, &p)| x.get(i)?.get(p as usize)).collect::<Result<Vec<_>>>()?;
        Tensor::stack(&rows, 0)?.matmul(&self.projection)
    }

    /// F_L: L2-normalised embeddings `[n, embed_dim]`.
    pub fn embed_texts(&self, ids: &Tensor) -> Result<Tensor> {
        candle_transformers::models::clip::div_l2_norm(&self.forward(ids)?)
    }
}

/// A whole CLIP of the RN50 kind (CLIP RN50, LIV, DecisionNCE): image and
/// text towers from one safetensors file in OpenAI CLIP's layout.
pub struct ClipResNet {
    pub visual: ModifiedResNet,
    pub text: TextTransformer,
}

impl ClipResNet {
    /// Loads `file` (made by `services/vle/convert_checkpoint.py` from a
    /// LIV, DecisionNCE or OpenAI RN50 checkpoint); a missing tensor or a
    /// wrong shape stops with the file, the tensor and the fix.
    pub fn load(
        file: &std::path::Path,
        vision: &ResNetConfig,
        text: &TextConfig,
        device: &candle_core::Device,
    ) -> std::result::Result<Self, crate::BackboneError> {
        const FIX: &str = "expected OpenAI CLIP RN50's state dict (visual.*, token_embedding.weight, transformer.resblocks.*, ln_final.*, text_projection): convert LIV / DecisionNCE / RN50.pt checkpoints with `python3 services/vle/convert_checkpoint.py --format liv|decisionnce|openai IN OUT.safetensors`";
        let bad = |message: String| crate::BackboneError::layout(file, message, FIX);
        if !file.exists() {
            return Err(bad("missing".into()));
        }
        // SAFETY: the file is only read, and not expected to change while loaded.
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[file], candle_core::DType::F32, device) }
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let visual = ModifiedResNet::new(vb.pp("visual"), vision).map_err(|e| bad(e.to_string()))?;
        let text = TextTransformer::new(vb, text).map_err(|e| bad(e.to_string()))?;
        Ok(ClipResNet { visual, text })
    }
}

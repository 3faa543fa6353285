//! roved's CLIP modified ResNet against open_clip's `ModifiedResNet` (the
//! OpenAI architecture) on the random-weight tower of `fixtures/rn50-tiny`
//! (made by `fixtures/make_rn50_fixture.py`).

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use roved_vle::rn50::{ModifiedResNet, ResNetConfig};
use std::path::Path;

#[test]
fn image_embeddings_match_open_clip_within_1e_4() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rn50-tiny");
    let cfg = ResNetConfig { layers: [1, 1, 1, 1], width: 4, heads: 2, image_size: 64, output_dim: 16 };
    // SAFETY: fixture files, read only.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu).unwrap() };
    let net = ModifiedResNet::new(vb.pp("visual"), &cfg).unwrap();
    let t = candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    let got = net.embed_images(&t["pixel_values"]).unwrap();
    let d: f32 = (&got - &t["image_embeds"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
    assert!(d <= 1e-4, "embeddings differ by {d}");
    // The two images' embeddings differ by far more than the tolerance (0.011).
    let e: f32 = (got.get(0).unwrap() - got.get(1).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar().unwrap();
    assert!(e > 5e-3, "{e}");
}

#[test]
fn text_embeddings_match_open_clip_within_1e_4() {
    use roved_vle::rn50::{TextConfig, TextTransformer};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rn50-tiny");
    let cfg = TextConfig { vocab_size: 1000, context_length: 77, width: 32, heads: 4, layers: 2, embed_dim: 16 };
    // SAFETY: fixture files, read only.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[dir.join("model.safetensors")], DType::F32, &Device::Cpu).unwrap() };
    let text = TextTransformer::new(vb, &cfg).unwrap();
    let t = candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    let got = text.embed_texts(&t["input_ids"].to_dtype(DType::U32).unwrap()).unwrap();
    let d: f32 = (&got - &t["text_embeds"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
    assert!(d <= 1e-4, "text embeddings differ by {d}");
    let e: f32 = (got.get(0).unwrap() - got.get(1).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar().unwrap();
    assert!(e > 5e-3, "{e}");
}

#[test]
fn a_checkpoint_missing_a_tensor_is_refused_with_the_conversion_hint() {
    use roved_vle::rn50::{ClipResNet, TextConfig};
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/rn50-tiny");
    let (vision, text) = (
        ResNetConfig { layers: [1, 1, 1, 1], width: 4, heads: 2, image_size: 64, output_dim: 16 },
        TextConfig { vocab_size: 1000, context_length: 77, width: 32, heads: 4, layers: 2, embed_dim: 16 },
    );
    assert!(ClipResNet::load(&dir.join("model.safetensors"), &vision, &text, &Device::Cpu).is_ok());
    let tmp = std::env::temp_dir().join(format!("roved-rn50-{}.safetensors", std::process::id()));
    let mut t = candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu).unwrap();
    t.remove("visual.layer3.0.bn2.running_var");
    candle_core::safetensors::save(&t, &tmp).unwrap();
    let e = ClipResNet::load(&tmp, &vision, &text, &Device::Cpu).err().expect("must fail").to_string();
    assert!(e.contains("visual.layer3.0.bn2.running_var") && e.contains(&tmp.display().to_string()) && e.contains("convert_checkpoint.py"), "{e}");
    std::fs::remove_file(&tmp).unwrap();
    let e = ClipResNet::load(&dir.join("nope.safetensors"), &vision, &text, &Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("nope.safetensors") && e.contains("missing"), "{e}");
}

#[test]
fn both_backbones_serve_the_backbone_interface() {
    use roved_vle::rn50::{ClipResNet, TextConfig};
    use roved_vle::{vle_rewards, Backbone, HfClip};
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let rn: Box<dyn Backbone> = Box::new(
        ClipResNet::load(
            &root.join("rn50-tiny/model.safetensors"),
            &ResNetConfig { layers: [1, 1, 1, 1], width: 4, heads: 2, image_size: 64, output_dim: 16 },
            &TextConfig { vocab_size: 1000, context_length: 77, width: 32, heads: 4, layers: 2, embed_dim: 16 },
            &Device::Cpu,
        )
        .unwrap(),
    );
    let vit: Box<dyn Backbone> = Box::new(HfClip::load(&root.join("clip-tiny"), &Device::Cpu).unwrap());
    for (b, dir) in [(rn, "rn50-tiny"), (vit, "clip-tiny")] {
        let t = candle_core::safetensors::load(root.join(dir).join("expected.safetensors"), &Device::Cpu).unwrap();
        assert_eq!((b.embed_dim(), b.image_size()), (16, 64));
        let img: Vec<f32> = b.embed_images(&t["pixel_values"]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let txt: Vec<f32> = b.embed_texts(&t["input_ids"].to_dtype(DType::U32).unwrap()).unwrap().get(0).unwrap().to_vec1().unwrap();
        // Eq. 3 over the two frames: cosines in [-1, 1], equal to the dot
        // products of the normalised embeddings.
        let r = vle_rewards(&img, &txt);
        for (k, r) in r.iter().enumerate() {
            let dot: f32 = img[k * 16..(k + 1) * 16].iter().zip(&txt).map(|(a, b)| a * b).sum();
            assert!((r - dot).abs() < 1e-5 && r.abs() <= 1.0, "{dir}: {r} vs {dot}");
        }
    }
}

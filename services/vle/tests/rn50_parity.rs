//! roved's CLIP RN50 (modified ResNet image tower, OpenAI text transformer)
//! against open_clip on the random-weight CLIP of `fixtures/rn50-tiny`
//! (made by `fixtures/make_rn50_fixture.py`, with the reference outputs).

use candle_core::{DType, Device, Tensor};
use roved_vle::rn50::{ClipResNet, ResNetConfig, TextConfig};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// The fixture's shapes.
fn tiny() -> (ResNetConfig, TextConfig) {
    (
        ResNetConfig { layers: [1, 1, 1, 1], width: 4, heads: 2, image_size: 64, output_dim: 16 },
        TextConfig { vocab_size: 1000, context_length: 77, width: 32, heads: 4, layers: 2, embed_dim: 16 },
    )
}

fn load(file: &Path) -> Result<ClipResNet, roved_vle::BackboneError> {
    let (vision, text) = tiny();
    ClipResNet::load(file, &vision, &text, &Device::Cpu)
}

fn expected(dir: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(dir).join("expected.safetensors"), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn image_embeddings_match_open_clip_within_1e_4() {
    let clip = load(&fixtures().join("rn50-tiny/model.safetensors")).unwrap();
    let t = expected("rn50-tiny");
    let got = clip.visual.embed_images(&t["pixel_values"]).unwrap();
    let d = max_abs_diff(&got, &t["image_embeds"]);
    assert!(d <= 1e-4, "embeddings differ by {d}");
    // The two images' embeddings differ by far more than the tolerance (0.011).
    let e = max_abs_diff(&got.get(0).unwrap(), &got.get(1).unwrap());
    assert!(e > 5e-3, "{e}");
}

#[test]
fn text_embeddings_match_open_clip_within_1e_4() {
    let clip = load(&fixtures().join("rn50-tiny/model.safetensors")).unwrap();
    let t = expected("rn50-tiny");
    let got = clip.text.embed_texts(&t["input_ids"].to_dtype(DType::U32).unwrap()).unwrap();
    let d = max_abs_diff(&got, &t["text_embeds"]);
    assert!(d <= 1e-4, "text embeddings differ by {d}");
    let e = max_abs_diff(&got.get(0).unwrap(), &got.get(1).unwrap());
    assert!(e > 5e-3, "{e}");
}

#[test]
fn a_checkpoint_missing_a_tensor_is_refused_with_the_conversion_hint() {
    let file = fixtures().join("rn50-tiny/model.safetensors");
    assert!(load(&file).is_ok());
    let tmp = std::env::temp_dir().join(format!("roved-rn50-{}.safetensors", std::process::id()));
    let mut t = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
    t.remove("visual.layer3.0.bn2.running_var");
    candle_core::safetensors::save(&t, &tmp).unwrap();
    let e = load(&tmp).err().expect("must fail").to_string();
    assert!(e.contains("visual.layer3.0.bn2.running_var") && e.contains(&tmp.display().to_string()) && e.contains("convert_checkpoint.py"), "{e}");
    std::fs::remove_file(&tmp).unwrap();
    let e = load(&fixtures().join("rn50-tiny/nope.safetensors")).err().unwrap().to_string();
    assert!(e.contains("nope.safetensors") && e.contains("missing"), "{e}");
}

#[test]
fn both_backbones_serve_the_backbone_interface() {
    use roved_vle::preprocess::{clip_pixels, Rgb8};
    use roved_vle::{Backbone, Clip, HfClip};
    let dev = Device::Cpu;
    let rn = load(&fixtures().join("rn50-tiny/model.safetensors")).unwrap();
    let rn_direct = load(&fixtures().join("rn50-tiny/model.safetensors")).unwrap();
    let vit_dir = fixtures().join("clip-tiny");
    let vit_direct = HfClip::load(&vit_dir, &dev).unwrap();
    // Two upright frames of another size (CLIP resizes and crops them).
    let frames: Vec<Rgb8> =
        (0..2u32).map(|k| Rgb8 { width: 96, height: 80, data: (0..96 * 80 * 3).map(|i| ((i as u32 * (7 + k)) % 251) as u8).collect() }).collect();
    let px: Vec<f32> = frames.iter().flat_map(|f| clip_pixels(f, 64)).collect();
    let pixels = Tensor::from_vec(px, (2, 3, 64, 64), &dev).unwrap();
    let direct = [rn_direct.visual.embed_images(&pixels).unwrap(), vit_direct.embed_images(&pixels).unwrap()];
    let backbones: [Box<dyn Backbone>; 2] = [Box::new(Clip::from_rn50(rn, &dev).unwrap()), Box::new(Clip::vit(&vit_dir, &dev).unwrap())];
    for ((b, want), dir) in backbones.iter().zip(direct).zip(["rn50-tiny", "clip-tiny"]) {
        assert_eq!((b.embed_dim(), b.image_size()), (16, 64));
        let img = b.embed_frames(&frames).unwrap();
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        assert!(img.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{dir}: frames go through CLIP's preprocessing");
        let t = expected(dir);
        let txt: Vec<f32> = t["text_embeds"].get(0).unwrap().to_vec1().unwrap();
        // Eq. 3 over the two frames: cosines in [-1, 1], equal to the dot
        // products of the normalised embeddings.
        let r = roved_pref::vle::rewards(&img, &txt).unwrap();
        for (k, r) in r.iter().enumerate() {
            let dot: f32 = img[k * 16..(k + 1) * 16].iter().zip(&txt).map(|(a, b)| a * b).sum();
            assert!((r - dot).abs() < 1e-5 && r.abs() <= 1.0, "{dir}: {r} vs {dot}");
        }
    }
}

//! roved's CLIP against Hugging Face transformers' `CLIPModel` on the
//! random-weight checkpoint of `fixtures/clip-tiny` (made by
//! `fixtures/make_clip_fixture.py`, with the reference's outputs).

use candle_core::{DType, Device, Tensor};
use roved_vle::HfClip;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/clip-tiny")
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn embeddings_match_transformers_within_1e_4() {
    let clip = HfClip::load(&fixture(), &Device::Cpu).unwrap();
    let t = candle_core::safetensors::load(fixture().join("expected.safetensors"), &Device::Cpu).unwrap();
    assert_eq!((clip.embed_dim(), clip.image_size()), (16, 64));
    let img = clip.embed_images(&t["pixel_values"]).unwrap();
    let txt = clip.embed_texts(&t["input_ids"].to_dtype(DType::U32).unwrap()).unwrap();
    let (di, dt) = (max_abs_diff(&img, &t["image_embeds"]), max_abs_diff(&txt, &t["text_embeds"]));
    assert!(di <= 1e-4, "image embeddings differ by {di}");
    assert!(dt <= 1e-4, "text embeddings differ by {dt}");
    // Not a trivial agreement: the inputs' embeddings differ by far more
    // than the tolerance (0.043 between the two images, 0.156 the texts).
    assert!(max_abs_diff(&img.get(0).unwrap(), &img.get(1).unwrap()) > 0.02);
    assert!(max_abs_diff(&txt.get(0).unwrap(), &txt.get(1).unwrap()) > 0.1);
}

#[test]
fn missing_or_misshapen_weights_are_refused_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("roved-clip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(fixture().join("config.json"), dir.join("config.json")).unwrap();
    let err = |dir: &Path| HfClip::load(dir, &Device::Cpu).err().expect("must fail").to_string();
    let e = err(&dir);
    assert!(e.contains("model.safetensors") && e.contains("missing") && e.contains("save_pretrained"), "{e}");
    let mut t = candle_core::safetensors::load(fixture().join("model.safetensors"), &Device::Cpu).unwrap();
    t.remove("vision_model.embeddings.class_embedding");
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    let e = err(&dir);
    assert!(e.contains("lacks tensor vision_model.embeddings.class_embedding"), "{e}");
    t.insert("vision_model.embeddings.class_embedding".into(), Tensor::zeros(31, DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, dir.join("model.safetensors")).unwrap();
    assert!(err(&dir).contains("has shape [31], config.json implies [32]"));
    std::fs::remove_dir_all(&dir).unwrap();
}

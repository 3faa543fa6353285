//! roved's CLIP preprocessing against torchvision's on PIL images (the
//! transform of OpenAI CLIP and open_clip): `fixtures/preprocess.safetensors`,
//! made by `fixtures/make_preprocess_fixture.py` at size 64.

use candle_core::Device;
use roved_vle::preprocess::{clip_pixels, resize_and_crop, Rgb8};

#[test]
fn resize_and_crop_give_the_reference_bytes_and_normalisation_its_values() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/preprocess.safetensors");
    let t = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
    let mut cases = 0;
    for i in 0.. {
        let Some(input) = t.get(&format!("input_{i}")) else { break };
        let (h, w, _) = input.dims3().unwrap();
        let img = Rgb8 { width: w, height: h, data: input.flatten_all().unwrap().to_vec1::<u8>().unwrap() };
        let want = t[&format!("cropped_{i}")].flatten_all().unwrap().to_vec1::<u8>().unwrap();
        let got = resize_and_crop(&img, 64);
        let wrong = got.data.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(wrong, 0, "image {i} ({w}x{h}): {wrong} of {} bytes differ", want.len());
        if i == 0 {
            let want: Vec<f32> = t["normalized_0"].flatten_all().unwrap().to_vec1().unwrap();
            let got = clip_pixels(&img, 64);
            let d = got.iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(d < 1e-5, "normalised pixels differ by {d}");
        }
        cases += 1;
    }
    assert_eq!(cases, 5);
}

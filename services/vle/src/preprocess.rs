//! CLIP's image preprocessing, as OpenAI CLIP and open_clip evaluate:
//! resize the shorter side to the model's size with bicubic resampling,
//! crop the centre square, scale to [0, 1], normalise by CLIP's mean and
//! standard deviation.
//!
//! The resize is Pillow's (`Image.resize(.., BICUBIC)`, which torchvision
//! calls on PIL images): separable, horizontal pass then vertical, the
//! bicubic kernel (a = -0.5) widened by the scale when shrinking
//! (antialiasing), 22-bit fixed-point weights, rounding to 8 bits after
//! each pass, so that the result is the same bytes as the reference's.

/// CLIP's per-channel mean and standard deviation (RGB).
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

/// An 8-bit RGB image, row-major `height x width x 3`.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: first input pixel and fixed-point weights (Pillow's
/// `precompute_coeffs` + `normalize_coeffs_8bpc`).
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = 2.0 * filter_scale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let w: Vec<f64> = (xmin..xmax).map(|x| bicubic((x as f64 - center + 0.5) / filter_scale)).collect();
            let total: f64 = w.iter().sum();
            let fixed = w
                .iter()
                .map(|&k| {
                    let k = if total != 0.0 { k / total } else { k };
                    let v = k * (1u32 << PRECISION_BITS) as f64;
                    (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i32
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One resampling pass along rows (`horizontal`) or columns.
fn pass(img: &Rgb8, out_w: usize, out_h: usize, horizontal: bool) -> Rgb8 {
    let coeffs = if horizontal { coefficients(img.width, out_w) } else { coefficients(img.height, out_h) };
    let mut data = vec![0u8; out_w * out_h * 3];
    let half = 1i64 << (PRECISION_BITS - 1);
    for y in 0..out_h {
        for x in 0..out_w {
            let (first, k) = if horizontal { &coeffs[x] } else { &coeffs[y] };
            for c in 0..3 {
                let mut sum = half;
                for (j, &w) in k.iter().enumerate() {
                    let (sx, sy) = if horizontal { (first + j, y) } else { (x, first + j) };
                    sum += img.data[(sy * img.width + sx) * 3 + c] as i64 * w as i64;
                }
                data[(y * out_w + x) * 3 + c] = clip8(sum);
            }
        }
    }
    Rgb8 { width: out_w, height: out_h, data }
}

/// Pillow's bicubic resize to `width x height`.
pub fn resize_bicubic(img: &Rgb8, width: usize, height: usize) -> Rgb8 {
    assert_eq!(img.data.len(), img.width * img.height * 3, "image data is not width x height x 3");
    let mut out = img.clone();
    if width != img.width {
        out = pass(&out, width, out.height, true);
    }
    if height != img.height {
        out = pass(&out, width, height, false);
    }
    out
}

/// Shorter side to `size` (the longer one scaled and truncated, as
/// torchvision), then the centre `size x size` crop (offsets rounded half
/// to even, as Python's `round`).
pub fn resize_and_crop(img: &Rgb8, size: usize) -> Rgb8 {
    let (w, h) = (img.width, img.height);
    let (nw, nh) = if w <= h { (size, size * h / w) } else { (size * w / h, size) };
    let resized = if (nw, nh) == (w, h) { img.clone() } else { resize_bicubic(img, nw, nh) };
    let offset = |total: usize| ((total - size) as f64 / 2.0).round_ties_even() as usize;
    let (left, top) = (offset(nw), offset(nh));
    let mut data = Vec::with_capacity(size * size * 3);
    for y in top..top + size {
        data.extend_from_slice(&resized.data[(y * nw + left) * 3..(y * nw + left + size) * 3]);
    }
    Rgb8 { width: size, height: size, data }
}

/// The model's input `3 x size x size` (channel-major), values
/// `(pixel / 255 - mean) / std`.
pub fn clip_pixels(img: &Rgb8, size: usize) -> Vec<f32> {
    let sq = resize_and_crop(img, size);
    let mut out = vec![0f32; 3 * size * size];
    for (i, px) in sq.data.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * size * size + i] = (px[c] as f32 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bicubic_kernel_by_hand() {
        assert_eq!(bicubic(0.0), 1.0);
        assert_eq!(bicubic(1.0), 0.0);
        assert_eq!(bicubic(2.0), 0.0);
        // a = -0.5 at 1.5: (((1.5 - 5) 1.5 + 8) 1.5 - 4) a = 0.125 a.
        assert!((bicubic(1.5) + 0.0625).abs() < 1e-12);
        assert!((bicubic(-0.5) - 0.5625).abs() < 1e-12);
    }

    #[test]
    fn a_constant_image_stays_constant_and_weights_sum_to_one() {
        let img = Rgb8 { width: 37, height: 23, data: vec![200; 37 * 23 * 3] };
        for (w, h) in [(64, 64), (10, 7), (37, 50)] {
            assert!(resize_bicubic(&img, w, h).data.iter().all(|&v| v == 200), "{w}x{h}");
        }
        for (_, k) in coefficients(100, 33) {
            let s: i64 = k.iter().map(|&x| x as i64).sum();
            assert!((s - (1 << PRECISION_BITS)).abs() <= k.len() as i64, "{s}");
        }
    }
}

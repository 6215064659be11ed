//! Image preprocessing, as transformers' `Qwen2VLImageProcessor` (the slow PIL/numpy one).
//!
//! Steps: `smart_resize` (factor patch x merge = 28, round-half-to-even), a PIL-exact bicubic
//! resize when the size changes, x * rescale_factor (in f64, then f32), `(x - mean) / std` in f32,
//! the still image repeated to `temporal_patch_size` frames, and patch rows emitted in 2x2-merge
//! order, each row `[channel][time][y][x]`. Also `preprocessor_config.json`
//! ([`PreprocessorConfig`]).

use std::path::Path;

use image::RgbImage;
use serde::Deserialize;

use crate::{Error, Result};

/// `preprocessor_config.json`: what the image processor does.
#[derive(Debug, Clone, PartialEq)]
pub struct PreprocessorConfig {
    pub min_pixels: usize,
    pub max_pixels: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub image_mean: [f32; 3],
    pub image_std: [f32; 3],
    pub rescale_factor: f64,
    pub do_resize: bool,
    pub do_rescale: bool,
    pub do_normalize: bool,
}

impl Default for PreprocessorConfig {
    /// transformers' `Qwen2VLImageProcessor` defaults (the real checkpoints' values, except
    /// max_pixels which the Hub files raise to 12845056).
    fn default() -> Self {
        PreprocessorConfig {
            min_pixels: 56 * 56,
            max_pixels: 28 * 28 * 1280,
            patch_size: 14,
            temporal_patch_size: 2,
            merge_size: 2,
            image_mean: [0.481_454_66, 0.457_827_5, 0.408_210_73],
            #[allow(clippy::excessive_precision)] // transformers' constants, verbatim
            image_std: [0.268_629_54, 0.261_302_58, 0.275_777_11],
            rescale_factor: 1.0 / 255.0,
            do_resize: true,
            do_rescale: true,
            do_normalize: true,
        }
    }
}

#[derive(Deserialize, Default)]
struct RawPreprocessor {
    min_pixels: Option<usize>,
    max_pixels: Option<usize>,
    size: Option<RawSize>,
    patch_size: Option<usize>,
    temporal_patch_size: Option<usize>,
    merge_size: Option<usize>,
    image_mean: Option<Vec<f32>>,
    image_std: Option<Vec<f32>>,
    rescale_factor: Option<f64>,
    do_resize: Option<bool>,
    do_rescale: Option<bool>,
    do_normalize: Option<bool>,
}

#[derive(Deserialize, Default)]
struct RawSize {
    shortest_edge: Option<usize>,
    longest_edge: Option<usize>,
}

impl PreprocessorConfig {
    /// Parses the text of a `preprocessor_config.json`. As in transformers, `min_pixels` /
    /// `max_pixels` win over `size.shortest_edge` / `size.longest_edge`.
    pub fn from_json_str(s: &str) -> Result<Self> {
        let raw: RawPreprocessor = serde_json::from_str(s)
            .map_err(|e| Error::config("preprocessor_config.json", format!("not valid: {e}")))?;
        let d = PreprocessorConfig::default();
        let size = raw.size.unwrap_or_default();
        let three = |v: Option<Vec<f32>>, d: [f32; 3], field: &str| -> Result<[f32; 3]> {
            match v {
                None => Ok(d),
                Some(v) if v.len() == 3 => Ok([v[0], v[1], v[2]]),
                Some(v) => Err(Error::config(
                    format!("preprocessor_config.{field}"),
                    format!("expected 3 values, got {}", v.len()),
                )),
            }
        };
        let c = PreprocessorConfig {
            min_pixels: raw
                .min_pixels
                .or(size.shortest_edge)
                .unwrap_or(d.min_pixels),
            max_pixels: raw.max_pixels.or(size.longest_edge).unwrap_or(d.max_pixels),
            patch_size: raw.patch_size.unwrap_or(d.patch_size),
            temporal_patch_size: raw.temporal_patch_size.unwrap_or(d.temporal_patch_size),
            merge_size: raw.merge_size.unwrap_or(d.merge_size),
            image_mean: three(raw.image_mean, d.image_mean, "image_mean")?,
            image_std: three(raw.image_std, d.image_std, "image_std")?,
            rescale_factor: raw.rescale_factor.unwrap_or(d.rescale_factor),
            do_resize: raw.do_resize.unwrap_or(true),
            do_rescale: raw.do_rescale.unwrap_or(true),
            do_normalize: raw.do_normalize.unwrap_or(true),
        };
        if c.patch_size == 0 || c.merge_size == 0 || c.temporal_patch_size == 0 {
            return Err(Error::config(
                "preprocessor_config.patch_size",
                "sizes must be > 0",
            ));
        }
        Ok(c)
    }

    /// Reads `preprocessor_config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let s = std::fs::read_to_string(path)
            .map_err(|e| Error::io(format!("reading {}", path.display()), e))?;
        Self::from_json_str(&s)
    }
}

/// One preprocessed image.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessedImage {
    /// `num_patches x patch_dim` values, row-major.
    pub pixel_values: Vec<f32>,
    /// `[t, h, w]` in patches (`image_grid_thw`).
    pub grid_thw: [usize; 3],
    /// Values per row (`channels * temporal_patch_size * patch_size^2`).
    pub patch_dim: usize,
    /// Size the image was resized to (height, width).
    pub resized_hw: (usize, usize),
}

impl ProcessedImage {
    /// Number of patch rows (`t * h * w`).
    pub fn num_patches(&self) -> usize {
        self.grid_thw.iter().product()
    }

    /// Number of `<|image_pad|>` tokens this image takes (`t * h * w / merge^2`).
    pub fn num_tokens(&self, merge_size: usize) -> usize {
        self.num_patches() / (merge_size * merge_size)
    }
}

/// transformers' `smart_resize`: both sides multiples of `factor`, area within
/// `[min_pixels, max_pixels]`, aspect ratio kept as well as possible. Returns `(height, width)`.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize)> {
    if height == 0 || width == 0 {
        return Err(Error::Planner(format!(
            "image: empty image {width}x{height}"
        )));
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(Error::Planner(format!(
            "image: absolute aspect ratio must be smaller than 200, got {}",
            h.max(w) / h.min(w)
        )));
    }
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as usize, w_bar as usize))
}

// ---- PIL-exact bicubic resampling (Pillow's Resample.c, 8 bits per channel) ----

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn bicubic_filter(x: f64) -> f64 {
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

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: per output pixel, the first input
/// index, the number of taps and fixed-point weights.
fn precompute_coeffs(in_size: usize, out_size: usize) -> (usize, Vec<(usize, usize)>, Vec<i32>) {
    const SUPPORT: f64 = 2.0;
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = SUPPORT * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut kk = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C casts truncate toward zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax - xmin;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = bicubic_filter((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..ksize {
            let v = if x < n && ww != 0.0 {
                k[x] / ww
            } else if x < n {
                k[x]
            } else {
                0.0
            };
            let f = v * (1u64 << PRECISION_BITS) as f64;
            kk[xx * ksize + x] = if v < 0.0 {
                (-0.5 + f) as i32
            } else {
                (0.5 + f) as i32
            };
        }
        bounds.push((xmin, n));
    }
    (ksize, bounds, kk)
}

#[inline]
fn clip8(v: i64) -> u8 {
    if v >= (1i64 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Resizes like `PIL.Image.resize((w, h), Image.BICUBIC)` on an RGB image, bit for bit.
pub fn resize_bicubic_pil(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    if in_w == out_w && in_h == out_h {
        return img.clone();
    }
    let src = img.as_raw();
    let (kh, bounds_h, kk_h) = precompute_coeffs(in_w, out_w);
    let (kv, bounds_v, kk_v) = precompute_coeffs(in_h, out_h);
    let half = 1i64 << (PRECISION_BITS - 1);
    // Horizontal pass (all rows; Pillow skips unused rows, which does not change the result).
    let tmp: Vec<u8> = if in_w != out_w {
        let mut tmp = vec![0u8; out_w * in_h * 3];
        for y in 0..in_h {
            let row = &src[y * in_w * 3..(y + 1) * in_w * 3];
            for (xx, &(xmin, n)) in bounds_h.iter().enumerate() {
                let k = &kk_h[xx * kh..xx * kh + n];
                let mut ss = [half; 3];
                for (x, &kx) in k.iter().enumerate() {
                    let p = &row[(xmin + x) * 3..(xmin + x) * 3 + 3];
                    for c in 0..3 {
                        ss[c] += p[c] as i64 * kx as i64;
                    }
                }
                for c in 0..3 {
                    tmp[(y * out_w + xx) * 3 + c] = clip8(ss[c]);
                }
            }
        }
        tmp
    } else {
        src.to_vec()
    };
    // Vertical pass.
    let out: Vec<u8> = if in_h != out_h {
        let mut out = vec![0u8; out_w * out_h * 3];
        for (yy, &(ymin, n)) in bounds_v.iter().enumerate() {
            let k = &kk_v[yy * kv..yy * kv + n];
            for xx in 0..out_w {
                let mut ss = [half; 3];
                for (y, &ky) in k.iter().enumerate() {
                    let p = &tmp[((ymin + y) * out_w + xx) * 3..((ymin + y) * out_w + xx) * 3 + 3];
                    for c in 0..3 {
                        ss[c] += p[c] as i64 * ky as i64;
                    }
                }
                for c in 0..3 {
                    out[(yy * out_w + xx) * 3 + c] = clip8(ss[c]);
                }
            }
        }
        out
    } else {
        tmp
    };
    RgbImage::from_raw(out_w as u32, out_h as u32, out).expect("buffer size matches")
}

/// The image processor.
#[derive(Debug, Clone)]
pub struct ImageProcessor {
    pub config: PreprocessorConfig,
}

impl ImageProcessor {
    pub fn new(config: PreprocessorConfig) -> Self {
        ImageProcessor { config }
    }

    /// The size `image` is resized to, `(height, width)`.
    pub fn target_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        let c = &self.config;
        if !c.do_resize {
            let f = c.patch_size * c.merge_size;
            if !height.is_multiple_of(f) || !width.is_multiple_of(f) {
                return Err(Error::Planner(format!(
                    "image: {width}x{height} is not a multiple of {f} and do_resize is off"
                )));
            }
            return Ok((height, width));
        }
        smart_resize(
            height,
            width,
            c.patch_size * c.merge_size,
            c.min_pixels,
            c.max_pixels,
        )
    }

    /// Preprocesses one still image.
    pub fn preprocess(&self, image: &RgbImage) -> Result<ProcessedImage> {
        let c = &self.config;
        let (h, w) = (image.height() as usize, image.width() as usize);
        let (rh, rw) = self.target_size(h, w)?;
        let resized;
        let img = if (rh, rw) != (h, w) {
            resized = resize_bicubic_pil(image, rw, rh);
            &resized
        } else {
            image
        };
        // Per-channel lookup of the normalised value of each byte, exactly as numpy computes it:
        // (u8 as f64 * scale) as f32, then (x - mean) / std in f32.
        let mut lut = [[0f32; 256]; 3];
        for (ch, l) in lut.iter_mut().enumerate() {
            for (v, out) in l.iter_mut().enumerate() {
                let mut x = if c.do_rescale {
                    (v as f64 * c.rescale_factor) as f32
                } else {
                    v as f32
                };
                if c.do_normalize {
                    x = (x - c.image_mean[ch]) / c.image_std[ch];
                }
                *out = x;
            }
        }
        let ps = c.patch_size;
        let m = c.merge_size;
        let tps = c.temporal_patch_size;
        let (gh, gw) = (rh / ps, rw / ps);
        let patch_dim = 3 * tps * ps * ps;
        let n = gh * gw;
        let mut out = vec![0f32; n * patch_dim];
        let raw = img.as_raw();
        let mut row = 0;
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        let py = (bh * m + mh) * ps;
                        let px = (bw * m + mw) * ps;
                        let dst = &mut out[row * patch_dim..(row + 1) * patch_dim];
                        for ch in 0..3 {
                            for t in 0..tps {
                                for y in 0..ps {
                                    let base = (ch * tps + t) * ps * ps + y * ps;
                                    let src_row = ((py + y) * rw + px) * 3;
                                    for x in 0..ps {
                                        dst[base + x] = lut[ch][raw[src_row + x * 3 + ch] as usize];
                                    }
                                }
                            }
                        }
                        row += 1;
                    }
                }
            }
        }
        Ok(ProcessedImage {
            pixel_values: out,
            grid_thw: [1, gh, gw],
            patch_dim,
            resized_hw: (rh, rw),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_transformers() {
        // Values computed with transformers' smart_resize.
        assert_eq!(
            smart_resize(448, 448, 28, 3136, 12845056).unwrap(),
            (448, 448)
        );
        assert_eq!(
            smart_resize(100, 130, 28, 3136, 12845056).unwrap(),
            (112, 140)
        );
        // 42 / 28 = 1.5 rounds to even (2), 70 / 28 = 2.5 rounds to even (2).
        assert_eq!(smart_resize(42, 70, 28, 3136, 12845056).unwrap(), (56, 56));
        assert_eq!(smart_resize(14, 14, 28, 3136, 12845056).unwrap(), (56, 56));
        assert_eq!(
            smart_resize(2000, 3000, 28, 3136, 1003520).unwrap(),
            (812, 1204)
        );
        assert!(smart_resize(1, 300, 28, 3136, 1003520).is_err());
    }

    #[test]
    fn patch_rows_in_merge_order() {
        let mut img = RgbImage::new(56, 28);
        for (x, y, p) in img.enumerate_pixels_mut() {
            // Encode the 14x14 patch index in the red channel.
            *p = image::Rgb([((y / 14) * 4 + x / 14) as u8, 0, 0]);
        }
        let cfg = PreprocessorConfig {
            do_normalize: false,
            do_rescale: false,
            min_pixels: 1,
            ..Default::default()
        };
        let p = ImageProcessor::new(cfg).preprocess(&img).unwrap();
        assert_eq!(p.grid_thw, [1, 2, 4]);
        // Merged cell (0,0): patches (0,0),(0,1),(1,0),(1,1); cell (0,1): (0,2),(0,3),(1,2),(1,3).
        let firsts: Vec<f32> = (0..8).map(|r| p.pixel_values[r * p.patch_dim]).collect();
        assert_eq!(firsts, vec![0., 1., 4., 5., 2., 3., 6., 7.]);
    }

    #[test]
    fn resize_to_same_size_is_identity() {
        let img = RgbImage::from_fn(30, 20, |x, y| image::Rgb([x as u8, y as u8, (x * y) as u8]));
        assert_eq!(resize_bicubic_pil(&img, 30, 20), img);
        let up = resize_bicubic_pil(&img, 60, 40);
        assert_eq!(up.dimensions(), (60, 40));
    }

    #[test]
    fn preprocessor_min_max_win_over_size() {
        let p = PreprocessorConfig::from_json_str(
            r#"{"min_pixels": 3136, "max_pixels": 12845056, "size": {"shortest_edge": 1, "longest_edge": 2}}"#,
        )
        .unwrap();
        assert_eq!((p.min_pixels, p.max_pixels), (3136, 12845056));
        let p = PreprocessorConfig::from_json_str(
            r#"{"size": {"shortest_edge": 10, "longest_edge": 20}}"#,
        )
        .unwrap();
        assert_eq!((p.min_pixels, p.max_pixels), (10, 20));
    }
}

//! Hugging Face image preprocessing, as `preprocessor_config.json` describes it: resize
//! (shortest edge, or to a fixed height and width), center crop, rescale and normalize, into
//! `[3, H, W]` f32. Also which part of the original frame the result covers, for patch lookup.
//!
//! Resizing is antialiased bicubic or bilinear (the config's `resample`) with PIL's kernels,
//! computed in floating point: it approximates `transformers`' torchvision resize (the golden
//! test bounds the difference). Frames already at the target size (e.g. `--image-size 224`
//! for DINO) are not resized and match exactly (`operators/tests/dino_golden.rs`).

use std::path::Path;

use serde::Deserialize;

use super::RgbImage;
use crate::core::error::{Error, Location, Result};

/// `size` / `crop_size` of a preprocessor config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum Size {
    /// Resize so the shorter side has this length, keeping the aspect ratio.
    ShortestEdge {
        /// The shorter side after resizing.
        shortest_edge: usize,
    },
    /// A fixed height and width.
    Exact {
        /// Height, pixels.
        height: usize,
        /// Width, pixels.
        width: usize,
    },
}

/// The keys of `preprocessor_config.json` that decide the pixels.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Preprocessor {
    /// Resize first.
    #[serde(default)]
    pub do_resize: bool,
    /// The resize target.
    pub size: Option<Size>,
    /// PIL's resampling filter number: 2 bilinear, 3 bicubic.
    #[serde(default = "bicubic")]
    pub resample: u32,
    /// Center crop after resizing.
    #[serde(default)]
    pub do_center_crop: bool,
    /// The crop.
    pub crop_size: Option<Size>,
    /// Multiply by `rescale_factor`.
    #[serde(default)]
    pub do_rescale: bool,
    /// Usually 1/255.
    #[serde(default = "one_over_255")]
    pub rescale_factor: f64,
    /// Subtract the mean and divide by the standard deviation, per channel.
    #[serde(default)]
    pub do_normalize: bool,
    /// Per-channel mean.
    #[serde(default)]
    pub image_mean: Vec<f64>,
    /// Per-channel standard deviation.
    #[serde(default)]
    pub image_std: Vec<f64>,
}

fn bicubic() -> u32 {
    3
}

fn one_over_255() -> f64 {
    1.0 / 255.0
}

/// Where a preprocessed frame came from in the original: `[x0, y0, x1, y1]`, normalized.
pub type View = [f64; 4];

impl Preprocessor {
    /// Reads `DIR/preprocessor_config.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("preprocessor_config.json");
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let p: Self = serde_json::from_str(&text).map_err(|e| Error::schema(Location::file(&path), format!("not a preprocessor config: {e}")))?;
        if ![2, 3].contains(&p.resample) {
            return Err(Error::schema(Location::file(&path), format!("resample {} is not supported (2 bilinear, 3 bicubic)", p.resample)));
        }
        if p.do_normalize && (p.image_mean.len() != 3 || p.image_std.len() != 3) {
            return Err(Error::schema(Location::file(&path), "image_mean and image_std need 3 values"));
        }
        Ok(p)
    }

    /// Height and width after resizing a `height x width` frame, HF's rule (the long side is
    /// truncated).
    fn resized(&self, height: usize, width: usize) -> [usize; 2] {
        match (self.do_resize, self.size) {
            (true, Some(Size::ShortestEdge { shortest_edge })) => {
                let (short, long) = (height.min(width), height.max(width));
                let other = shortest_edge * long / short;
                if height <= width { [shortest_edge, other] } else { [other, shortest_edge] }
            }
            (true, Some(Size::Exact { height, width })) => [height, width],
            _ => [height, width],
        }
    }

    /// `[height, width]` of the model input for a `height x width` frame, and the view it
    /// covers; an error if the crop is larger than the resized frame.
    pub fn geometry(&self, height: usize, width: usize) -> Result<([usize; 2], View)> {
        let [rh, rw] = self.resized(height, width);
        let [ch, cw] = match (self.do_center_crop, self.crop_size) {
            (true, Some(Size::Exact { height, width })) => [height, width],
            (true, Some(Size::ShortestEdge { shortest_edge })) => [shortest_edge, shortest_edge],
            _ => [rh, rw],
        };
        if ch > rh || cw > rw || ch == 0 || cw == 0 {
            return Err(Error::Config(format!("preprocessing: a {height}x{width} frame resizes to {rh}x{rw}, smaller than the {ch}x{cw} crop")));
        }
        let (top, left) = ((rh - ch) / 2, (rw - cw) / 2);
        Ok(([ch, cw], [left as f64 / rw as f64, top as f64 / rh as f64, (left + cw) as f64 / rw as f64, (top + ch) as f64 / rh as f64]))
    }

    /// The model input `[3, H, W]` (channel-major) of one frame.
    pub fn pixels(&self, image: &RgbImage) -> Result<Vec<f32>> {
        let [rh, rw] = self.resized(image.height, image.width);
        let resized =
            if [rh, rw] == [image.height, image.width] { image.pixels.iter().map(|&v| f64::from(v)).collect() } else { resize(image, rh, rw, self.filter()) };
        let ([ch, cw], _) = self.geometry(image.height, image.width)?;
        let (top, left) = ((rh - ch) / 2, (rw - cw) / 2);
        let mut out = vec![0f32; 3 * ch * cw];
        for c in 0..3 {
            for y in 0..ch {
                for x in 0..cw {
                    let mut v = resized[((top + y) * rw + left + x) * 3 + c];
                    if self.do_rescale {
                        v *= self.rescale_factor;
                    }
                    if self.do_normalize {
                        v = (v - self.image_mean[c]) / self.image_std[c];
                    }
                    out[(c * ch + y) * cw + x] = v as f32;
                }
            }
        }
        Ok(out)
    }
}

/// A resampling filter: its support radius and kernel.
#[derive(Clone, Copy)]
struct Filter {
    support: f64,
    kernel: fn(f64) -> f64,
}

impl Preprocessor {
    fn filter(&self) -> Filter {
        match self.resample {
            2 => Filter { support: 1.0, kernel: |x| (1.0 - x.abs()).max(0.0) },
            _ => Filter { support: 2.0, kernel: cubic },
        }
    }
}

/// PIL's bicubic kernel (a = -0.5).
fn cubic(x: f64) -> f64 {
    let (a, x) = (-0.5, x.abs());
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// Antialiased resampling weights from `input` to `output` samples: for each output sample, the
/// first input index and the normalized weights (PIL's `precompute_coeffs`).
fn coefficients(input: usize, output: usize, filter: Filter) -> Vec<(usize, Vec<f64>)> {
    let scale = input as f64 / output as f64;
    let filter_scale = scale.max(1.0);
    let support = filter.support * filter_scale;
    (0..output)
        .map(|i| {
            let centre = (i as f64 + 0.5) * scale;
            let lo = (centre - support + 0.5).floor().max(0.0) as usize;
            let hi = ((centre + support + 0.5).floor() as usize).min(input);
            let mut w: Vec<f64> = (lo..hi).map(|j| (filter.kernel)((j as f64 - centre + 0.5) / filter_scale)).collect();
            let total: f64 = w.iter().sum();
            if total != 0.0 {
                w.iter_mut().for_each(|v| *v /= total);
            }
            (lo, w)
        })
        .collect()
}

/// Antialiased resize of an RGB frame, horizontal then vertical pass, each clamped to [0, 255].
fn resize(image: &RgbImage, height: usize, width: usize, filter: Filter) -> Vec<f64> {
    let (iw, ih) = (image.width, image.height);
    let horizontal = coefficients(iw, width, filter);
    let mut mid = vec![0f64; ih * width * 3];
    for y in 0..ih {
        for (x, (lo, w)) in horizontal.iter().enumerate() {
            for c in 0..3 {
                let v: f64 = w.iter().enumerate().map(|(k, wk)| wk * f64::from(image.pixels[(y * iw + lo + k) * 3 + c])).sum();
                mid[(y * width + x) * 3 + c] = v.clamp(0.0, 255.0);
            }
        }
    }
    let vertical = coefficients(ih, height, filter);
    let mut out = vec![0f64; height * width * 3];
    for (y, (lo, w)) in vertical.iter().enumerate() {
        for x in 0..width {
            for c in 0..3 {
                let v: f64 = w.iter().enumerate().map(|(k, wk)| wk * mid[((lo + k) * width + x) * 3 + c]).sum();
                out[(y * width + x) * 3 + c] = v.clamp(0.0, 255.0);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn processor(size: Size, crop: Option<Size>) -> Preprocessor {
        Preprocessor {
            do_resize: true,
            size: Some(size),
            resample: 3,
            do_center_crop: crop.is_some(),
            crop_size: crop,
            do_rescale: true,
            rescale_factor: 1.0 / 255.0,
            do_normalize: false,
            image_mean: vec![],
            image_std: vec![],
        }
    }

    #[test]
    fn geometry_follows_the_hf_rules() {
        // DINOv2's processor on a 480x640 frame: shortest edge 256 -> 256x341, crop 224.
        let p = processor(Size::ShortestEdge { shortest_edge: 256 }, Some(Size::Exact { height: 224, width: 224 }));
        let ([h, w], view) = p.geometry(480, 640).unwrap();
        assert_eq!([h, w], [224, 224]);
        let expect = [58.0 / 341.0, 16.0 / 256.0, 282.0 / 341.0, 240.0 / 256.0];
        assert!(view.iter().zip(expect).all(|(a, b)| (a - b).abs() < 1e-12), "{view:?}");
        assert!(processor(Size::Exact { height: 8, width: 8 }, Some(Size::Exact { height: 16, width: 16 })).geometry(8, 8).is_err());
    }

    #[test]
    fn resizing_keeps_constants_and_is_skipped_at_the_target_size() {
        let grey = RgbImage { pixels: vec![77; 30 * 20 * 3], width: 30, height: 20 };
        let p = processor(Size::Exact { height: 7, width: 11 }, None);
        let out = p.pixels(&grey).unwrap();
        assert_eq!(out.len(), 3 * 7 * 11);
        assert!(out.iter().all(|v| (v - 77.0 / 255.0).abs() < 1e-6));
        let same = processor(Size::Exact { height: 20, width: 30 }, None)
            .pixels(&RgbImage { pixels: (0..1800).map(|i| (i % 251) as u8).collect(), width: 30, height: 20 })
            .unwrap();
        assert!((same[1] - 3.0 / 255.0).abs() < 1e-7, "channel 0, pixel 1 is byte 3: {}", same[1]);
    }
}

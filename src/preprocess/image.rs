//! Camera image → RGB CHW, from any `sensor_msgs/Image`-like buffer (8-bit encodings, any row padding).
use super::error::PreprocessError;
use std::str::FromStr;
use tch::{Kind, Tensor};

/// Largest accepted side; anything bigger is treated as a malformed message, not allocated.
pub const MAX_IMAGE_SIDE: u32 = 8192;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
    Mono8,
}

impl Encoding {
    pub fn channels(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Rgba8 | Self::Bgra8 => 4,
            Self::Mono8 => 1,
        }
    }

    /// Byte offsets of R, G, B within one pixel.
    fn rgb_offsets(self) -> [usize; 3] {
        match self {
            Self::Rgb8 | Self::Rgba8 => [0, 1, 2],
            Self::Bgr8 | Self::Bgra8 => [2, 1, 0],
            Self::Mono8 => [0, 0, 0],
        }
    }
}

impl FromStr for Encoding {
    type Err = PreprocessError;
    /// ROS `sensor_msgs/image_encodings` names.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "rgb8" => Self::Rgb8,
            "bgr8" => Self::Bgr8,
            "rgba8" => Self::Rgba8,
            "bgra8" => Self::Bgra8,
            "mono8" | "8UC1" => Self::Mono8,
            other => return Err(PreprocessError::UnknownEncoding(other.to_string())),
        })
    }
}

/// A borrowed view of an image message's pixel buffer.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    pub width: u32,
    pub height: u32,
    /// Bytes per row, ≥ width · channels (row padding allowed).
    pub step: u32,
    pub encoding: Encoding,
    pub data: &'a [u8],
}

impl ImageView<'_> {
    pub fn validate(&self) -> Result<(), PreprocessError> {
        if self.width == 0 || self.height == 0 {
            return Err(PreprocessError::ZeroSize);
        }
        if self.width > MAX_IMAGE_SIDE || self.height > MAX_IMAGE_SIDE {
            return Err(PreprocessError::TooLarge { what: "image side", value: self.width.max(self.height) as u64, max: MAX_IMAGE_SIDE as u64 });
        }
        let min_step = self.width as u64 * self.encoding.channels() as u64;
        if (self.step as u64) < min_step {
            return Err(PreprocessError::StepTooSmall { step: self.step as u64, min: min_step });
        }
        let need = self.step as u64 * self.height as u64;
        if (self.data.len() as u64) < need {
            return Err(PreprocessError::DataTooShort { len: self.data.len() as u64, need });
        }
        Ok(())
    }
}

/// Converts images into the model's input, reusing its buffer between frames.
#[derive(Debug, Default)]
pub struct ImagePreprocessor {
    chw: Vec<u8>,
}

impl ImagePreprocessor {
    /// Planar RGB u8 at native size (3 × H × W), in the reused buffer.
    pub fn to_rgb_planar(&mut self, img: &ImageView) -> Result<&[u8], PreprocessError> {
        img.validate()?;
        let (w, h) = (img.width as usize, img.height as usize);
        let ch = img.encoding.channels();
        let off = img.encoding.rgb_offsets();
        self.chw.resize(3 * h * w, 0);
        let (r_plane, rest) = self.chw.split_at_mut(h * w);
        let (g_plane, b_plane) = rest.split_at_mut(h * w);
        for y in 0..h {
            let row = &img.data[y * img.step as usize..][..w * ch];
            let (r, g, b) = (&mut r_plane[y * w..][..w], &mut g_plane[y * w..][..w], &mut b_plane[y * w..][..w]);
            for (x, px) in row.chunks_exact(ch).enumerate() {
                r[x] = px[off[0]];
                g[x] = px[off[1]];
                b[x] = px[off[2]];
            }
        }
        Ok(&self.chw)
    }

    /// (1, 3, out_h, out_w) float RGB in 0..255. Resized with antialiased bilinear when the size differs
    /// (the `lite` model takes the 1024 × 256 camera at 512 × 128).
    pub fn to_tensor(&mut self, img: &ImageView, out_hw: [i64; 2]) -> Result<Tensor, PreprocessError> {
        let (w, h) = (img.width as i64, img.height as i64);
        let planar = self.to_rgb_planar(img)?;
        let t = Tensor::from_slice(planar).view([1, 3, h, w]).to_kind(Kind::Float);
        Ok(if [h, w] == out_hw { t } else { t.internal_upsample_bilinear2d_aa(out_hw, false, None, None) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2 × 2 image, pixel (x, y) has R = 10·y + x, G = 100 + R, B = 200 + R; rows padded to `step`.
    fn make(enc: Encoding, step: usize) -> Vec<u8> {
        let mut data = vec![0xEEu8; step * 2];
        for y in 0..2 {
            for x in 0..2 {
                let r = (10 * y + x) as u8;
                let px: Vec<u8> = match enc {
                    Encoding::Rgb8 => vec![r, 100 + r, 200 + r],
                    Encoding::Bgr8 => vec![200 + r, 100 + r, r],
                    Encoding::Rgba8 => vec![r, 100 + r, 200 + r, 255],
                    Encoding::Bgra8 => vec![200 + r, 100 + r, r, 255],
                    Encoding::Mono8 => vec![r],
                };
                let c = px.len();
                data[y * step + x * c..][..c].copy_from_slice(&px);
            }
        }
        data
    }

    #[test]
    fn every_encoding_with_and_without_row_padding() {
        for enc in [Encoding::Rgb8, Encoding::Bgr8, Encoding::Rgba8, Encoding::Bgra8, Encoding::Mono8] {
            for pad in [0usize, 3, 64] {
                let step = 2 * enc.channels() + pad;
                let data = make(enc, step);
                let view = ImageView { width: 2, height: 2, step: step as u32, encoding: enc, data: &data };
                let mut pre = ImagePreprocessor::default();
                let out = pre.to_rgb_planar(&view).unwrap().to_vec();
                let expect: Vec<u8> = if enc == Encoding::Mono8 {
                    // mono8 is replicated to all three channels
                    [0u8, 1, 10, 11].repeat(3)
                } else {
                    vec![0, 1, 10, 11, 100, 101, 110, 111, 200, 201, 210, 211]
                };
                assert_eq!(out, expect, "{enc:?} pad {pad}");
            }
        }
    }

    #[test]
    fn malformed_images_are_errors() {
        let data = vec![0u8; 12];
        let v = |w, h, step, data: &'static [u8]| ImageView { width: w, height: h, step, encoding: Encoding::Rgb8, data };
        let d: &'static [u8] = Box::leak(data.into_boxed_slice());
        assert!(matches!(v(2, 2, 5, d).validate(), Err(PreprocessError::StepTooSmall { step: 5, min: 6 })));
        assert!(matches!(v(2, 3, 6, d).validate(), Err(PreprocessError::DataTooShort { len: 12, need: 18 })));
        assert!(matches!(v(0, 2, 6, d).validate(), Err(PreprocessError::ZeroSize)));
        assert!(matches!(v(100_000, 1, 300_000, d).validate(), Err(PreprocessError::TooLarge { .. })));
        assert!(matches!("yuv422".parse::<Encoding>(), Err(PreprocessError::UnknownEncoding(_))));
        assert_eq!("bgra8".parse::<Encoding>().unwrap(), Encoding::Bgra8);
    }

    #[test]
    fn resizes_to_model_input() {
        let data = vec![128u8; 8 * 4 * 3];
        let view = ImageView { width: 8, height: 4, step: 24, encoding: Encoding::Rgb8, data: &data };
        let t = ImagePreprocessor::default().to_tensor(&view, [2, 4]).unwrap();
        assert_eq!(t.size(), vec![1, 3, 2, 4]);
        // A constant image stays constant under any interpolation.
        assert!((t - 128.0).abs().max().double_value(&[]) < 1e-4);
    }
}

//! The f32 reference forward pass of every AutoScaler model (docs/NUMERICS.md §1-§7, §11, §12),
//! on the whole image, in HWC layout: it walks the model's op list ([`crate::model_file::Network`])
//! on every pyramid level and, for attention models, once more for the attention net on F_1.
//!
//! It follows the float rules of the spec literally — in particular the bilinear rule of
//! NUMERICS.md §3 with an f32 ratio `n_in/n_out`, PyTorch's `F.interpolate(align_corners=False)`
//! — so it matches the PyTorch model to float rounding (the golden test,
//! `tools/tests/reference_golden.rs`, states the metric). For calibration
//! ([`crate::calibrate`]), [`Reference::run_observed`] hands every op's output at every pyramid
//! level to a [`LayerObserver`].

use std::fmt;

use autoscaler::format::InputNorm;
use autoscaler::pyramid::InputTables;
use rayon::prelude::*;

use crate::model_file::{Conv, FloatModel, FloatOpKind, Fusion, Src, SubNet};

/// A dense f32 map, `[height][width][channels]`, row-major, channels innermost.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Values per pixel.
    pub channels: usize,
    /// `height·width·channels` values.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor of zeros.
    pub fn zeros(height: usize, width: usize, channels: usize) -> Self {
        Tensor {
            height,
            width,
            channels,
            data: vec![0.0; height * width * channels],
        }
    }

    /// The channel vector at `(y, x)`.
    ///
    /// # Panics
    /// If `(y, x)` is outside the map.
    pub fn pixel(&self, y: usize, x: usize) -> &[f32] {
        assert!(y < self.height && x < self.width, "pixel outside the map");
        let i = (y * self.width + x) * self.channels;
        &self.data[i..i + self.channels]
    }
}

/// NUMERICS.md §13's tables of `image` for a model with `norm` (`None` without §13): the
/// engine's, so the reference sees the very pixels the int8 engine does.
fn input_tables(norm: InputNorm, image: &ReferenceImage<'_>) -> Option<InputTables> {
    match norm {
        InputNorm::None => None,
        InputNorm::Image => {
            let row = image.width * image.channels;
            Some(InputTables::from_rows(
                image.channels,
                image.pixels.chunks_exact(row),
            ))
        }
    }
}

/// A borrowed u8 image, `[height][width][channels]` packed rows (the pixels the model sees:
/// gray models take the luma of NUMERICS.md §1, computed by the caller).
#[derive(Debug, Clone, Copy)]
pub struct ReferenceImage<'a> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// 1 (gray) or 3 (RGB).
    pub channels: usize,
    /// `width·height·channels` bytes.
    pub pixels: &'a [u8],
}

/// What the reference computes for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceOutput {
    /// Descriptors `[H][W][C_out]` (NUMERICS.md §7).
    pub descriptors: Tensor,
    /// Attention weights `[H][W][K]` (softmax of the logits), attention variants only.
    pub attention: Option<Tensor>,
}

/// Receives intermediate results of [`Reference::run_observed`].
pub trait LayerObserver {
    /// Output of op `op` (index into [`crate::model_file::Network::ops`]) at pyramid level
    /// `level` (index into the model's scales): for a conv after BN, residual sum and ReLU, i.e.
    /// the tensor the int8 engine stores with that op's `(s, z)` (NUMERICS.md §8, §11).
    /// Attention ops are reported at the level of factor 1 only.
    fn op_output(&mut self, op: usize, level: usize, output: &Tensor);

    /// The fused descriptors (NUMERICS.md §7), before the §12 normalisation.
    fn descriptors(&mut self, _descriptors: &Tensor) {}
}

/// An observer that ignores everything.
struct NoObserver;

impl LayerObserver for NoObserver {
    fn op_output(&mut self, _: usize, _: usize, _: &Tensor) {}
}

/// Why the reference refused an input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ReferenceError {
    /// Width or height is 0.
    EmptyImage,
    /// The image has a channel count the model does not take.
    Channels {
        /// Channels of the image.
        image: usize,
        /// Channels the model takes.
        model: usize,
    },
    /// `pixels.len()` is not `width·height·channels`.
    PixelCount {
        /// Expected bytes.
        expected: usize,
        /// Bytes given.
        actual: usize,
    },
    /// At this image size, two tensors an op combines (residual, add, concat) differ in map
    /// size (a strided graph whose sizes only line up for some image sizes).
    Shape {
        /// The op.
        op: String,
        /// `(height, width)` of its first input (a conv: its output).
        expected: (usize, usize),
        /// `(height, width)` of the other tensor.
        found: (usize, usize),
    },
}

impl fmt::Display for ReferenceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::EmptyImage => write!(f, "the image is empty (width or height 0)"),
            Self::Channels { image, model } => {
                write!(f, "the image has {image} channels, the model takes {model}")
            }
            Self::PixelCount { expected, actual } => {
                write!(
                    f,
                    "the image buffer has {actual} bytes, expected {expected}"
                )
            }
            Self::Shape {
                op,
                expected,
                found,
            } => write!(
                f,
                "op {op}: combines a {}x{} map with a {}x{} one at this image size",
                expected.1, expected.0, found.1, found.0
            ),
        }
    }
}

impl std::error::Error for ReferenceError {}

/// A conv with weights rearranged for the HWC inner loop: `[ky][kx][in][out]` (depthwise:
/// `[ky][kx][c]`).
struct PreparedConv {
    kernel: usize,
    stride: usize,
    depthwise: bool,
    c_in: usize,
    c_out: usize,
    weights: Vec<f32>,
    bias: Vec<f32>,
}

impl PreparedConv {
    fn new(conv: &Conv) -> Self {
        let (k, ci, co) = (conv.kernel, conv.in_channels, conv.out_channels);
        let per = conv.taps_per_channel() / (k * k);
        let mut weights = vec![0f32; k * k * per * co];
        for o in 0..co {
            for t in 0..k * k {
                for i in 0..per {
                    weights[(t * per + i) * co + o] = conv.weights[(o * k * k + t) * per + i];
                }
            }
        }
        PreparedConv {
            kernel: k,
            stride: conv.stride,
            depthwise: conv.depthwise,
            c_in: ci,
            c_out: co,
            weights,
            bias: conv.bias.clone(),
        }
    }

    /// Output map size: `ceil(n / stride)` on each axis (NUMERICS.md §11).
    fn out_size(&self, x: &Tensor) -> (usize, usize) {
        let s = self.stride;
        (x.height.div_ceil(s), x.width.div_ceil(s))
    }

    /// `y = act(bias + conv(x) [+ residual])` with zero padding at this map's border
    /// (NUMERICS.md §4, §11). The residual has the output's shape (checked by the caller).
    fn apply(&self, x: &Tensor, residual: Option<&Tensor>, relu: bool) -> Tensor {
        debug_assert_eq!(x.channels, self.c_in);
        let (h, w) = self.out_size(x);
        let co = self.c_out;
        let mut out = Tensor::zeros(h, w, co);
        // Rows are independent and each is summed in a fixed order: the result does not depend
        // on the thread count.
        out.data
            .par_chunks_mut((w * co).max(1))
            .enumerate()
            .for_each(|(y, row)| self.apply_row(x, y, row));
        if let Some(r) = residual {
            for (o, &rv) in out.data.iter_mut().zip(&r.data) {
                *o += rv;
            }
        }
        if relu {
            relu_in_place(&mut out);
        }
        out
    }

    /// One output row `y` of the conv, bias included, without residual and activation: output
    /// pixel `o` reads input pixels `stride·o − pad + t`.
    fn apply_row(&self, x: &Tensor, y: usize, row: &mut [f32]) {
        let (h, w_in, ci, co) = (x.height, x.width, self.c_in, self.c_out);
        let (s, pad) = (self.stride, self.kernel / 2);
        let w_out = row.len() / co.max(1);
        for px in row.chunks_exact_mut(co) {
            px.copy_from_slice(&self.bias);
        }
        let per = if self.depthwise { 1 } else { ci };
        for ky in 0..self.kernel {
            let Some(yy) = (y * s + ky).checked_sub(pad).filter(|&v| v < h) else {
                continue;
            };
            let in_row = &x.data[yy * w_in * ci..(yy + 1) * w_in * ci];
            for kx in 0..self.kernel {
                let taps = &self.weights[(ky * self.kernel + kx) * per * co..][..per * co];
                // Output columns whose tap (kx) lands inside the map: 0 ≤ s·xo + kx − pad < w_in.
                let x_lo = pad.saturating_sub(kx).div_ceil(s);
                let x_hi = (w_in + pad).saturating_sub(kx).div_ceil(s).min(w_out);
                for xo in x_lo..x_hi {
                    let xi = xo * s + kx - pad;
                    let acc = &mut row[xo * co..(xo + 1) * co];
                    let input = &in_row[xi * ci..(xi + 1) * ci];
                    if self.depthwise {
                        for ((a, &v), &wv) in acc.iter_mut().zip(input).zip(taps) {
                            *a += v * wv;
                        }
                        continue;
                    }
                    for (&v, wrow) in input.iter().zip(taps.chunks_exact(co)) {
                        // About half the inputs are ReLU zeros; skipping them changes at most
                        // the sign of a zero sum, never a value.
                        if v == 0.0 {
                            continue;
                        }
                        for (a, &wv) in acc.iter_mut().zip(wrow) {
                            *a += v * wv;
                        }
                    }
                }
            }
        }
    }
}

fn relu_in_place(t: &mut Tensor) {
    for v in &mut t.data {
        *v = v.max(0.0);
    }
}

/// One axis tap of the float bilinear rule (NUMERICS.md §3).
#[derive(Debug, Clone, Copy, PartialEq)]
struct FloatTap {
    i0: usize,
    i1: usize,
    w0: f32,
    w1: f32,
}

/// NUMERICS.md §3, float: `src = max(0, (d + 0.5)·(n_in/n_out) − 0.5)` with an f32 ratio, as
/// PyTorch computes it (`area_pixel_compute_source_index`).
fn float_taps(n_in: usize, n_out: usize) -> Vec<FloatTap> {
    let ratio = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|d| {
            let src = (ratio * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(n_in - 1);
            let w1 = (src - i0 as f32).clamp(0.0, 1.0);
            FloatTap {
                i0,
                i1: (i0 + 1).min(n_in - 1),
                w0: 1.0 - w1,
                w1,
            }
        })
        .collect()
}

/// Bilinear resampling of a map to `out_h × out_w` (NUMERICS.md §3): x first, then y, in the
/// order of PyTorch's CPU kernel, `(v00·wx0 + v01·wx1)·wy0 + (v10·wx0 + v11·wx1)·wy1`.
/// The identity size returns a copy.
pub fn resize_bilinear(t: &Tensor, out_h: usize, out_w: usize) -> Tensor {
    if t.height == out_h && t.width == out_w {
        return t.clone();
    }
    let c = t.channels;
    let xs = float_taps(t.width, out_w);
    let ys = float_taps(t.height, out_h);
    let mut out = Tensor::zeros(out_h, out_w, c);
    for (dy, ty) in ys.iter().enumerate() {
        let r0 = &t.data[ty.i0 * t.width * c..][..t.width * c];
        let r1 = &t.data[ty.i1 * t.width * c..][..t.width * c];
        for (dx, tx) in xs.iter().enumerate() {
            let o = &mut out.data[(dy * out_w + dx) * c..][..c];
            let (a0, a1) = (tx.i0 * c, tx.i1 * c);
            for (ch, ov) in o.iter_mut().enumerate() {
                let top = r0[a0 + ch] * tx.w0 + r0[a1 + ch] * tx.w1;
                let bot = r1[a0 + ch] * tx.w0 + r1[a1 + ch] * tx.w1;
                *ov = top * ty.w0 + bot * ty.w1;
            }
        }
    }
    out
}

/// The f32 forward pass of one model, with weights prepared once.
pub struct Reference<'m> {
    model: &'m FloatModel,
    /// All convs in blob order ([`crate::model_file::Network::convs`]).
    convs: Vec<PreparedConv>,
}

impl<'m> Reference<'m> {
    /// Prepares `model`'s weights for the HWC inner loop.
    pub fn new(model: &'m FloatModel) -> Self {
        let convs = model.net.convs.iter().map(PreparedConv::new).collect();
        Reference { model, convs }
    }

    /// The model this reference runs.
    pub fn model(&self) -> &FloatModel {
        self.model
    }

    /// Descriptors (and attention) of `image`.
    ///
    /// # Errors
    /// [`ReferenceError`] when the image is empty, its channel count differs from the model's
    /// input channels, or its buffer has the wrong length; [`ReferenceError::Shape`] when the
    /// graph's maps do not line up at this image size.
    pub fn run(&self, image: ReferenceImage<'_>) -> Result<ReferenceOutput, ReferenceError> {
        self.run_observed(image, &mut NoObserver)
    }

    /// As [`Reference::run`], reporting every op output and the descriptors to `observer`.
    ///
    /// # Errors
    /// As [`Reference::run`].
    pub fn run_observed(
        &self,
        image: ReferenceImage<'_>,
        observer: &mut dyn LayerObserver,
    ) -> Result<ReferenceOutput, ReferenceError> {
        let cfg = &self.model.config;
        if image.width == 0 || image.height == 0 {
            return Err(ReferenceError::EmptyImage);
        }
        if image.channels != cfg.input_channels {
            return Err(ReferenceError::Channels {
                image: image.channels,
                model: cfg.input_channels,
            });
        }
        let expected = image.width * image.height * image.channels;
        if image.pixels.len() != expected {
            return Err(ReferenceError::PixelCount {
                expected,
                actual: image.pixels.len(),
            });
        }
        let (h, w) = (image.height, image.width);
        // NUMERICS.md §13 with the engine's own tables (the rule is integer-exact), then §1:
        // x = (p − 128) / 128, exact in f32.
        let tables = input_tables(cfg.input_norm, &image);
        let c = image.channels;
        let input = Tensor {
            height: h,
            width: w,
            channels: c,
            data: image
                .pixels
                .iter()
                .enumerate()
                .map(|(i, &p)| {
                    let p = tables.as_ref().map_or(p, |t| t.map(i % c, p));
                    (f32::from(p) - 128.0) / 128.0
                })
                .collect(),
        };

        let mut upsampled = Vec::with_capacity(cfg.scales.len());
        let mut unit_features = None;
        for (level, s) in cfg.scales.iter().enumerate() {
            let features = if s.is_one() {
                self.run_net(SubNet::Feature, &input, level, observer)?
            } else {
                // NUMERICS.md §2: every level from the original image, rounded size.
                let ph = pyramid_len(h, s.num, s.den);
                let pw = pyramid_len(w, s.num, s.den);
                let level_input = resize_bilinear(&input, ph, pw);
                self.run_net(SubNet::Feature, &level_input, level, observer)?
            };
            // NUMERICS.md §5, §11: F_s from its own size back to H×W (identity when equal).
            upsampled.push(resize_bilinear(&features, h, w));
            if s.is_one() {
                unit_features = Some(features);
            }
        }

        let (mut descriptors, attention) = match cfg.variant.fusion() {
            Fusion::Single => (upsampled.swap_remove(0), None),
            Fusion::Concat => (concat_channels(&upsampled), None),
            Fusion::Attention => {
                // Config validation: attention models have the factor 1.
                let level = cfg.unit_scale_index().unwrap_or(0);
                let f1 = unit_features.unwrap_or_else(|| upsampled[level].clone());
                let logits = self.run_net(SubNet::Attention, &f1, level, observer)?;
                // NUMERICS.md §11: logits smaller than W×H are upsampled before the softmax.
                let attention = softmax_channels(&resize_bilinear(&logits, h, w));
                (fuse(&attention, &upsampled), Some(attention))
            }
        };
        observer.descriptors(&descriptors);
        if cfg.normalize {
            normalize_pixels(&mut descriptors);
        }
        Ok(ReferenceOutput {
            descriptors,
            attention,
        })
    }

    /// Runs the ops of `net` on `input` (the level for the feature net, F_1 for the attention
    /// net); returns the net's last op's output (F_s, or the logits).
    fn run_net(
        &self,
        net: SubNet,
        input: &Tensor,
        level: usize,
        obs: &mut dyn LayerObserver,
    ) -> Result<Tensor, ReferenceError> {
        let ops = &self.model.net.ops;
        let mut values: Vec<Option<Tensor>> = vec![None; ops.len()];
        // Free a tensor after its last reader (the maps of a whole image add up).
        let mut last_use: Vec<usize> = (0..ops.len()).collect();
        for (i, op) in ops.iter().enumerate() {
            for r in op.references() {
                if let Src::Op(j) = r {
                    last_use[j] = last_use[j].max(i);
                }
            }
        }
        let mut last = None;
        for (i, op) in ops.iter().enumerate().filter(|(_, op)| op.net == net) {
            let get = |s: Src| -> &Tensor {
                match s {
                    Src::Input => input,
                    // The network refers to earlier ops of the same net only, each still held.
                    Src::Op(j) => values[j].as_ref().unwrap_or(input),
                }
            };
            let same = |a: &Tensor, b: &Tensor| -> Result<(), ReferenceError> {
                if (a.height, a.width) == (b.height, b.width) {
                    Ok(())
                } else {
                    Err(ReferenceError::Shape {
                        op: op.name.clone(),
                        expected: (a.height, a.width),
                        found: (b.height, b.width),
                    })
                }
            };
            let x = get(op.inputs[0]);
            let y = match op.kind {
                FloatOpKind::Conv {
                    layer,
                    residual,
                    relu,
                } => {
                    let conv = &self.convs[layer];
                    let res = residual.map(get);
                    if let Some(r) = res {
                        let (oh, ow) = conv.out_size(x);
                        same(&Tensor::zeros(oh, ow, 0), r)?;
                    }
                    conv.apply(x, res, relu)
                }
                FloatOpKind::Relu => {
                    let mut y = x.clone();
                    relu_in_place(&mut y);
                    y
                }
                FloatOpKind::Upsample { to } => {
                    let t = get(to);
                    resize_bilinear(x, t.height, t.width)
                }
                FloatOpKind::Concat => {
                    let maps: Vec<&Tensor> = op.inputs.iter().map(|&s| get(s)).collect();
                    for m in &maps[1..] {
                        same(x, m)?;
                    }
                    concat_refs(&maps)
                }
                FloatOpKind::Add { relu } => {
                    let b = get(op.inputs[1]);
                    same(x, b)?;
                    let mut y = x.clone();
                    for (v, &bv) in y.data.iter_mut().zip(&b.data) {
                        *v += bv;
                    }
                    if relu {
                        relu_in_place(&mut y);
                    }
                    y
                }
            };
            obs.op_output(i, level, &y);
            for r in op.references() {
                if let Src::Op(j) = r {
                    if last_use[j] == i {
                        values[j] = None;
                    }
                }
            }
            values[i] = Some(y);
            last = Some(i);
        }
        Ok(last
            .and_then(|i| values[i].take())
            .unwrap_or_else(|| input.clone()))
    }
}

/// NUMERICS.md §12, float: `D̂ = D / max(‖D‖₂, 1e-12)` per pixel.
fn normalize_pixels(d: &mut Tensor) {
    for px in d.data.chunks_exact_mut(d.channels.max(1)) {
        let norm = px.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        for v in px.iter_mut() {
            *v /= norm;
        }
    }
}

/// NUMERICS.md §2 size; the config validation guarantees `num ≥ 1`.
fn pyramid_len(n: usize, num: u32, den: u32) -> usize {
    autoscaler::numerics::pyramid_size(n, num, den).expect("validated scale: num >= 1")
}

/// Channel concatenation in factor order (NUMERICS.md §7).
fn concat_channels(maps: &[Tensor]) -> Tensor {
    concat_refs(&maps.iter().collect::<Vec<_>>())
}

/// Channel concatenation of maps of one size, in order (NUMERICS.md §7, §11).
fn concat_refs(maps: &[&Tensor]) -> Tensor {
    let (h, w) = (maps[0].height, maps[0].width);
    let total: usize = maps.iter().map(|m| m.channels).sum();
    let mut out = Tensor::zeros(h, w, total);
    for p in 0..h * w {
        let mut off = p * total;
        for m in maps {
            let c = m.channels;
            out.data[off..off + c].copy_from_slice(&m.data[p * c..(p + 1) * c]);
            off += c;
        }
    }
    out
}

/// Float softmax over each pixel's channels (NUMERICS.md §6):
/// `a_k = exp(l_k − max l) / Σ_j exp(l_j − max l)`.
fn softmax_channels(logits: &Tensor) -> Tensor {
    let mut out = logits.clone();
    for px in out.data.chunks_exact_mut(logits.channels) {
        let m = px.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for v in px.iter_mut() {
            // libm, not the platform's expf: the same bits on every host, so calibration (and
            // hence the blob) does not depend on the machine that runs convert-weights.
            *v = libm::expf(*v - m);
            sum += *v;
        }
        for v in px.iter_mut() {
            *v /= sum;
        }
    }
    out
}

/// `D = Σ_k a_k · up_k(F_k)` (NUMERICS.md §7), summed in factor order.
fn fuse(attention: &Tensor, upsampled: &[Tensor]) -> Tensor {
    let c = upsampled[0].channels;
    let mut out = Tensor::zeros(attention.height, attention.width, c);
    for (p, d) in out.data.chunks_exact_mut(c).enumerate() {
        let a = &attention.data[p * attention.channels..(p + 1) * attention.channels];
        for (k, up) in upsampled.iter().enumerate() {
            let u = &up.data[p * c..(p + 1) * c];
            for (dv, &uv) in d.iter_mut().zip(u) {
                *dv += a[k] * uv;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_taps_follow_align_corners_false() {
        // 4 → 2: src = 2·(d + 0.5) − 0.5 = 0.5, 2.5.
        let t = float_taps(4, 2);
        assert_eq!((t[0].i0, t[0].i1, t[0].w1), (0, 1, 0.5));
        assert_eq!((t[1].i0, t[1].i1, t[1].w1), (2, 3, 0.5));
        // 2 → 4: src = 0.5·(d + 0.5) − 0.5 = −0.25 → 0, 0.25, 0.75, 1.25 (i1 clamps).
        let t = float_taps(2, 4);
        assert_eq!((t[0].i0, t[0].w1), (0, 0.0));
        assert_eq!((t[1].i0, t[1].w1), (0, 0.25));
        assert_eq!((t[3].i0, t[3].i1, t[3].w1), (1, 1, 0.25));
    }

    #[test]
    fn conv_zero_pads_at_the_border() {
        // One channel, all-ones 3×3 kernel, bias 0.5, on a 2×3 map of ones: a pixel sees as many
        // ones as its in-map neighbourhood has.
        let conv = Conv {
            kernel: 3,
            stride: 1,
            depthwise: false,
            in_channels: 1,
            out_channels: 1,
            weights: vec![1.0; 9],
            bias: vec![0.5],
        };
        let x = Tensor {
            height: 2,
            width: 3,
            channels: 1,
            data: vec![1.0; 6],
        };
        let y = PreparedConv::new(&conv).apply(&x, None, false);
        assert_eq!(y.data, vec![4.5, 6.5, 4.5, 4.5, 6.5, 4.5]);
    }

    #[test]
    fn softmax_sums_to_one() {
        let l = Tensor {
            height: 1,
            width: 1,
            channels: 3,
            data: vec![1.0, 2.0, 3.0],
        };
        let a = softmax_channels(&l);
        let s: f32 = a.data.iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!(a.data[2] > a.data[1] && a.data[1] > a.data[0]);
    }
}

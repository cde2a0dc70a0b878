//! Shared helpers of the engine's integration tests: a small PRNG, random valid quantized blobs
//! written by the crate's one blob writer (`autoscaler::format::BlobSpec`), random images, and a plain whole-image reference
//! implementation of NUMERICS.md written independently of the engine's kernels.
#![allow(dead_code)]

use autoscaler::format::{
    BlobSpec, FusionRecord, Header, InputKind, LayerKind, LayerRecord, LayerTensors, Model,
    NetworkSpec, Variant,
};
use autoscaler::numerics::{
    bilinear_q20, clamp_i8, pyramid_pixel, quantize_multiplier, requantize, resample_tap,
    softmax_exp_table, softmax_q15, upsample_q4,
};
use autoscaler::{ImageView, PixelFormat};

/// xorshift64* — deterministic, no dependencies.
pub struct Rng(pub u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 {
            0
        } else {
            self.next() % n
        }
    }
    pub fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + self.below((hi - lo + 1) as u64) as i64
    }
    pub fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Shape of a random model.
#[derive(Clone, Debug)]
pub struct Spec {
    pub variant: Variant,
    pub input: InputKind,
    pub channels: u16,
    pub scales: Vec<(u8, u8)>,
    pub feature_blocks: u8,
    pub attention_blocks: u8,
}

impl Spec {
    pub fn single(channels: u16, blocks: u8) -> Self {
        Spec {
            variant: Variant::Single,
            input: InputKind::Rgb,
            channels,
            scales: vec![(1, 1)],
            feature_blocks: blocks,
            attention_blocks: 0,
        }
    }
    pub fn concat(channels: u16, blocks: u8, scales: &[(u8, u8)]) -> Self {
        Spec {
            variant: Variant::Concat,
            input: InputKind::Rgb,
            channels,
            scales: scales.to_vec(),
            feature_blocks: blocks,
            attention_blocks: 0,
        }
    }
    pub fn attention(channels: u16, fb: u8, ab: u8, scales: &[(u8, u8)]) -> Self {
        Spec {
            variant: Variant::Attention,
            input: InputKind::Rgb,
            channels,
            scales: scales.to_vec(),
            feature_blocks: fb,
            attention_blocks: ab,
        }
    }
    /// The paper's x4 model (factors 1/2, 1, 3/2, 2) with C channels, 5 + 4 blocks.
    pub fn x4(channels: u16) -> Self {
        Self::attention(channels, 5, 4, &[(1, 2), (1, 1), (3, 2), (2, 1)])
    }
    pub fn gray(mut self) -> Self {
        self.input = InputKind::Gray;
        self
    }
}

/// A random but well-conditioned quantized model: weights uniform in ±127, multipliers chosen
/// so activations spread over the int8 range rather than saturate.
///
/// Format 1 fixes the layer table's layout by the header's block counts: the stem; per
/// feature block a 3×3 conv and a residual one; per attention block the same; the 1×1 head.
pub fn random_blob(spec: &Spec, rng: &mut Rng) -> Vec<u8> {
    let mut num = [0u8; 4];
    let mut den = [0u8; 4];
    for (k, &(n, d)) in spec.scales.iter().enumerate() {
        num[k] = n;
        den[k] = d;
    }
    let mut h = Header {
        total_len: 0,
        variant: spec.variant,
        input: spec.input,
        channels: spec.channels,
        scale_count: spec.scales.len() as u8,
        feature_blocks: spec.feature_blocks,
        attention_blocks: spec.attention_blocks,
        scale_num: num,
        scale_den: den,
        layer_count: 0,
        layer_table_offset: 0,
        fusion_offset: 0,
        softmax_offset: 0,
        version: autoscaler::format::VERSION_1,
        normalize: false,
        input_norm: autoscaler::InputNorm::None,
        norm_rounding: autoscaler::format::NormRounding::Nearest,
        op_count: 0,
        op_table_offset: 0,
    };
    h.layer_count = h.expected_layer_count();

    struct Owned {
        record: LayerRecord,
        weights: Vec<i8>,
        bias: Vec<i32>,
        multipliers: Vec<i32>,
        shifts: Vec<u8>,
    }
    let mut owned = Vec::new();
    let mut prev_zero: i8 = 0;
    let mut block_in: i8 = 0;
    let mut feature_zero: i8 = 0;
    for i in 0..usize::from(h.layer_count) {
        let s = v1_layer(&h, i);
        if s.place == Place::AttentionStart {
            prev_zero = feature_zero;
        }
        if matches!(s.place, Place::BlockStart | Place::AttentionStart) {
            block_in = prev_zero;
        }
        let z_out: i8 = if s.relu {
            rng.range(-128, -90) as i8
        } else {
            rng.range(-20, 20) as i8
        };
        let taps = (s.kind.kernel() * s.kind.kernel()) as f64 * f64::from(s.in_channels);
        let (rm, rn) = quantize_multiplier(0.5 + rng.unit());
        let record = LayerRecord {
            kind: s.kind,
            relu: s.relu,
            residual: s.residual,
            in_channels: s.in_channels,
            out_channels: s.out_channels,
            input_zero: prev_zero,
            output_zero: z_out,
            residual_zero: if s.residual { block_in } else { 0 },
            residual_shift: if s.residual { rn } else { 0 },
            residual_multiplier: if s.residual { rm } else { 0 },
            input_scale: 0.02,
            output_scale: 0.02,
            weights_offset: 0,
            bias_offset: 0,
            multiplier_offset: 0,
            shift_offset: 0,
        };
        prev_zero = z_out;
        if s.place == Place::FeatureEnd {
            feature_zero = z_out;
        }
        let weights = rng
            .bytes(record.weights_len())
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let out = usize::from(s.out_channels);
        let (mut bias, mut multipliers, mut shifts) = (vec![], vec![], vec![]);
        for _ in 0..out {
            bias.push(rng.range(-3000, 3000) as i32);
            let real = (0.5 + rng.unit()) / (taps.sqrt() * 45.0);
            let (m, n) = quantize_multiplier(real);
            multipliers.push(m);
            shifts.push(n);
        }
        owned.push(Owned {
            record,
            weights,
            bias,
            multipliers,
            shifts,
        });
    }
    let (m, n) = quantize_multiplier((0.5 + rng.unit()) / f64::from(1u32 << 19));
    let fusion = FusionRecord {
        multiplier: m,
        shift: n,
        feature_zero,
        feature_scale: 0.05,
        descriptor_scale: 0.05,
    };
    let table = (spec.variant == Variant::Attention)
        .then(|| softmax_exp_table((0.01 + 0.1 * rng.unit()) as f32));
    let layers: Vec<LayerTensors> = owned
        .iter()
        .map(|o| LayerTensors {
            record: o.record,
            weights: &o.weights,
            bias: &o.bias,
            multipliers: &o.multipliers,
            shifts: &o.shifts,
        })
        .collect();
    let blob_spec = BlobSpec {
        variant: spec.variant,
        input: spec.input,
        channels: spec.channels,
        scales: &spec.scales,
        network: NetworkSpec::Blocks {
            feature_blocks: spec.feature_blocks,
            attention_blocks: spec.attention_blocks,
        },
        layers: &layers,
        fusion,
        softmax: table.as_ref(),
    };
    let mut blob = vec![0u8; blob_spec.blob_len().expect("valid spec")];
    blob_spec.write(&mut blob).expect("valid spec");
    Model::parse(&blob).expect("random blob parses");
    blob
}

/// A random image with some structure (gradients + noise) so that resampling matters.
pub fn random_image(w: usize, h: usize, format: PixelFormat, rng: &mut Rng) -> Vec<u8> {
    let c = format.bytes_per_pixel();
    let mut v = Vec::with_capacity(w * h * c);
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                let base = (x * 7 + y * 5 + ch * 40) as u64 % 256;
                v.push(((base + rng.below(64)) % 256) as u8);
            }
        }
    }
    v
}

/// Plain whole-map 3×3 / 1×1 conv straight from NUMERICS.md §8 (no frames, no tiling).
pub fn ref_conv(
    model: &Model,
    index: usize,
    input: &[i8],
    w: usize,
    h: usize,
    residual: Option<&[i8]>,
) -> Vec<i8> {
    let l = model.layer(index).unwrap();
    let r = l.record;
    let cin = usize::from(r.in_channels);
    let cout = usize::from(r.out_channels);
    let k = r.kind.kernel() as isize;
    let half = k / 2;
    let mut out = vec![0i8; w * h * cout];
    for y in 0..h {
        for x in 0..w {
            for o in 0..cout {
                let mut acc: i64 = 0;
                for ky in 0..k {
                    for kx in 0..k {
                        let iy = y as isize + ky - half;
                        let ix = x as isize + kx - half;
                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                            continue; // padding: x = z_in contributes 0
                        }
                        for ci in 0..cin {
                            let xv = input[(iy as usize * w + ix as usize) * cin + ci];
                            let wv = l.weight(o, ky as usize, kx as usize, ci).unwrap();
                            acc += i64::from(wv) * (i64::from(xv) - i64::from(r.input_zero));
                        }
                    }
                }
                let acc = i32::try_from(acc)
                    .unwrap()
                    .saturating_add(l.bias(o).unwrap());
                let mut v = i32::from(r.output_zero).saturating_add(requantize(
                    acc,
                    l.multiplier(o).unwrap(),
                    l.shift(o).unwrap(),
                ));
                if r.residual {
                    let rv = residual.unwrap()[(y * w + x) * cout + o];
                    v = v.saturating_add(requantize(
                        i32::from(rv) - i32::from(r.residual_zero),
                        r.residual_multiplier,
                        r.residual_shift,
                    ));
                }
                let lo = if r.relu { r.output_zero } else { -128 };
                out[(y * w + x) * cout + o] = clamp_i8(v, lo);
            }
        }
    }
    out
}

/// Whole-level pyramid image (NUMERICS.md §2, §3).
pub fn ref_pyramid(img: &ImageView, lw: usize, lh: usize) -> Vec<i8> {
    let c = img.format().bytes_per_pixel();
    let (w, h) = (img.width(), img.height());
    let mut out = Vec::with_capacity(lw * lh * c);
    for dy in 0..lh {
        let ty = resample_tap(dy, h, lh).unwrap();
        for dx in 0..lw {
            let tx = resample_tap(dx, w, lw).unwrap();
            for ch in 0..c {
                let p = |x: usize, y: usize| i32::from(img.pixel(x, y).unwrap()[ch]);
                let v = bilinear_q20(
                    p(tx.i0, ty.i0),
                    p(tx.i1, ty.i0),
                    p(tx.i0, ty.i1),
                    p(tx.i1, ty.i1),
                    tx.lambda10,
                    ty.lambda10,
                );
                out.push(pyramid_pixel(v));
            }
        }
    }
    out
}

/// Output of the whole-image reference.
pub struct RefOut {
    pub descriptors: Vec<i8>,
    pub attention: Vec<u16>,
    pub features: Vec<Vec<i8>>,
}

/// The whole network on the whole image, layer by layer on full maps (NUMERICS.md §1–§8).
pub fn reference(model: &Model, img: &ImageView) -> RefOut {
    let (w, h) = (img.width(), img.height());
    let c = model.channels();
    let fb = model.feature_blocks();
    let k_count = model.scales().len();
    let mut feats = Vec::new();
    let mut dims = Vec::new();
    for s in model.scales() {
        let (lw, lh) = (s.size(w).unwrap(), s.size(h).unwrap());
        let p = ref_pyramid(img, lw, lh);
        let mut x = ref_conv(model, 0, &p, lw, lh, None);
        for b in 0..fb {
            let t = ref_conv(model, 1 + 2 * b, &x, lw, lh, None);
            x = ref_conv(model, 2 + 2 * b, &t, lw, lh, Some(&x));
        }
        feats.push(x);
        dims.push((lw, lh));
    }
    let z_f = model.fusion().feature_zero;
    let mut attention = Vec::new();
    if model.variant() == Variant::Attention {
        let unit = model.unit_scale().unwrap();
        let mut x: Vec<i8> = feats[unit].iter().map(|&v| v.max(z_f)).collect();
        let base = 1 + 2 * fb;
        for b in 0..model.attention_blocks() {
            let t = ref_conv(model, base + 2 * b, &x, w, h, None);
            x = ref_conv(model, base + 1 + 2 * b, &t, w, h, Some(&x));
        }
        let logits = ref_conv(model, base + 2 * model.attention_blocks(), &x, w, h, None);
        let table = model.softmax_table().unwrap();
        attention = vec![0u16; w * h * k_count];
        for p in 0..w * h {
            softmax_q15(
                &logits[p * k_count..(p + 1) * k_count],
                &table,
                &mut attention[p * k_count..(p + 1) * k_count],
            );
        }
    }
    let dc = model.descriptor_channels();
    let fr = model.fusion();
    let mut desc = vec![0i8; w * h * dc];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let up = |k: usize, ch: usize| {
                let (lw, lh) = dims[k];
                let tx = resample_tap(x, lw, w).unwrap();
                let ty = resample_tap(y, lh, h).unwrap();
                let f = |xx: usize, yy: usize| {
                    i32::from(feats[k][(yy * lw + xx) * c + ch]) - i32::from(z_f)
                };
                upsample_q4(bilinear_q20(
                    f(tx.i0, ty.i0),
                    f(tx.i1, ty.i0),
                    f(tx.i0, ty.i1),
                    f(tx.i1, ty.i1),
                    tx.lambda10,
                    ty.lambda10,
                ))
            };
            let rq = |acc: i32| clamp_i8(requantize(acc, fr.multiplier, fr.shift), -128);
            for ch in 0..c {
                match model.variant() {
                    Variant::Attention => {
                        let mut acc = 0i32;
                        for k in 0..k_count {
                            acc += i32::from(attention[p * k_count + k]) * up(k, ch);
                        }
                        desc[p * dc + ch] = rq(acc);
                    }
                    _ => {
                        for k in 0..k_count {
                            desc[p * dc + k * c + ch] = rq(32768 * up(k, ch));
                        }
                    }
                }
            }
        }
    }
    RefOut {
        descriptors: desc,
        attention,
        features: feats,
    }
}

/// Runs the engine into full buffers with `config`.
pub fn run_engine(
    model: &Model,
    img: &ImageView,
    config: &autoscaler::ExtractConfig,
    attention: bool,
) -> (Vec<i8>, Vec<u16>) {
    let n = autoscaler::scratch_len(
        model,
        img.width(),
        img.height(),
        &config.with_attention(attention),
    )
    .unwrap();
    let mut scratch = vec![0i8; n];
    let mut desc = vec![0i8; img.width() * img.height() * model.descriptor_channels()];
    let mut att = vec![0u16; img.width() * img.height() * model.scales().len()];
    autoscaler::extract_into(
        model,
        img,
        config,
        &mut scratch,
        &mut desc,
        attention.then_some(&mut att[..]),
    )
    .unwrap();
    (desc, att)
}

/// Where a format-1 layer sits, as far as [`random_blob`]'s zero-point chain cares.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Place {
    /// The first conv of a feature block.
    BlockStart,
    /// The first conv of the first attention block (reads ReLU(F), whose zero is F's).
    AttentionStart,
    /// The second conv of the feature net's last block: F.
    FeatureEnd,
    /// Anything else.
    Other,
}

/// Layer `i` of a format-1 table (FORMAT.md §2's order): its shape, flags and place. Each
/// net's last block has no final ReLU; the head is a 1×1 conv C → K without ReLU.
struct V1Layer {
    kind: LayerKind,
    in_channels: u16,
    out_channels: u16,
    relu: bool,
    residual: bool,
    place: Place,
}

fn v1_layer(h: &Header, i: usize) -> V1Layer {
    let (fb, ab) = (
        usize::from(h.feature_blocks),
        usize::from(h.attention_blocks),
    );
    let conv = |relu, residual, place| V1Layer {
        kind: LayerKind::Conv3x3,
        in_channels: h.channels,
        out_channels: h.channels,
        relu,
        residual,
        place,
    };
    if i == 0 {
        return V1Layer {
            in_channels: h.input.channels() as u16,
            ..conv(true, false, Place::Other)
        };
    }
    let j = i - 1;
    if j < 2 * fb {
        let last = j / 2 + 1 == fb;
        return match j % 2 {
            0 => conv(true, false, Place::BlockStart),
            _ if last => conv(false, true, Place::FeatureEnd),
            _ => conv(true, true, Place::Other),
        };
    }
    let j = j - 2 * fb;
    if j < 2 * ab {
        let last = j / 2 + 1 == ab;
        return match j % 2 {
            0 if j == 0 => conv(true, false, Place::AttentionStart),
            0 => conv(true, false, Place::BlockStart),
            _ => conv(!last, true, Place::Other),
        };
    }
    V1Layer {
        kind: LayerKind::Conv1x1,
        out_channels: u16::from(h.scale_count),
        ..conv(false, false, Place::Other)
    }
}

//! The float model as training exports it: `NAME.json` config + `NAME.safetensors` tensors
//! (docs/FORMAT.md §1, §1.1), loaded, validated and BN-folded (docs/NUMERICS.md §4, §11).
//!
//! Both config versions load into one description of the network, [`Network`]: a list of ops in
//! topological order (every input, residual and upsample target is an earlier op or the net's
//! input), each with its kind, inputs, parameters and — for a conv — its BN-folded tensors. A
//! version-1 config (stem, residual blocks, ReLU(F₁), head; NUMERICS.md §4, §6) is spelt out as
//! such a list once, in [`Network::from_blocks`]; a version-2 config is its layer lists
//! (NUMERICS.md §11). The f32 reference ([`crate::reference`]), calibration
//! ([`crate::calibrate`]), the quantizer and the blob writer ([`crate::quantize`]) all walk it.
//!
//! Every conv already has BN folded into an f32 weight and bias, computed in f64 exactly as
//! NUMERICS.md §4 prescribes, so the reference and the quantizer start from the same numbers.

use std::fmt;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};
use serde::Deserialize;
use serde_json::Value;

/// The model variants of FORMAT.md §1, and the version-2 graph models of §1.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// Feature net alone at factor 1.
    Single,
    /// Two factors, features concatenated (NUMERICS.md §7).
    Concat2,
    /// AutoScaler with two factors and scale attention.
    X2,
    /// AutoScaler with four factors and scale attention.
    X4,
    /// A version-2 config (FORMAT.md §1.1): layer lists, with an attention list when it has
    /// more than one scale.
    Graph {
        /// Whether the model has an attention list (K > 1).
        attention: bool,
    },
}

impl Variant {
    /// Parses the `variant` string of a version-1 JSON config.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "single" => Some(Self::Single),
            "concat2" => Some(Self::Concat2),
            "x2" => Some(Self::X2),
            "x4" => Some(Self::X4),
            _ => None,
        }
    }

    /// The name used in the JSON config (`graph` for version 2, which has no variant field).
    pub fn name(self) -> &'static str {
        match self {
            Self::Single => "single",
            Self::Concat2 => "concat2",
            Self::X2 => "x2",
            Self::X4 => "x4",
            Self::Graph { .. } => "graph",
        }
    }

    /// Whether the variant has the attention net (NUMERICS.md §6).
    pub fn has_attention(self) -> bool {
        matches!(self, Self::X2 | Self::X4 | Self::Graph { attention: true })
    }

    /// How the per-scale feature maps become the descriptor (NUMERICS.md §7).
    pub fn fusion(self) -> Fusion {
        match self {
            Self::Single | Self::Graph { attention: false } => Fusion::Single,
            Self::Concat2 => Fusion::Concat,
            Self::X2 | Self::X4 | Self::Graph { attention: true } => Fusion::Attention,
        }
    }
}

/// NUMERICS.md §7: how the upsampled F_s combine into D.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fusion {
    /// `D = F_1` (one scale).
    Single,
    /// `D = [up(F_1), up(F_2), …]`.
    Concat,
    /// `D = Σ_k a_k·up(F_k)` with the attention net's softmax weights.
    Attention,
}

/// A down-sample factor `num/den` (NUMERICS.md §2), reduced, `1 ≤ num, den ≤ 16`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Scale {
    /// Numerator.
    pub num: u32,
    /// Denominator.
    pub den: u32,
}

impl Scale {
    /// The factor 1.
    pub const ONE: Scale = Scale { num: 1, den: 1 };

    /// The reduced fraction `num/den` with `num, den ≤ 16` equal to `s` within 1e-9, if any.
    pub fn from_f64(s: f64) -> Option<Self> {
        if !(s.is_finite() && s > 0.0) {
            return None;
        }
        // The smallest denominator first gives the reduced fraction.
        (1..=16u32).find_map(|den| {
            let num = (s * f64::from(den)).round();
            let ok = (1.0..=16.0).contains(&num) && (num / f64::from(den) - s).abs() <= 1e-9;
            ok.then_some(Scale {
                num: num as u32,
                den,
            })
        })
    }

    /// The factor as an f64.
    pub fn as_f64(self) -> f64 {
        f64::from(self.num) / f64::from(self.den)
    }

    /// Whether this is the factor 1.
    pub fn is_one(self) -> bool {
        self.num == self.den
    }
}

/// One layer of a version-2 layer list (FORMAT.md §1.1), as the JSON names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerSpec {
    /// Its name (unique in its list, not `input`).
    pub name: String,
    /// Its inputs: earlier layers of the same list or `input`.
    pub inputs: Vec<String>,
    /// What it computes.
    pub op: LayerOp,
}

/// The op of a [`LayerSpec`] with its keys (NUMERICS.md §11).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LayerOp {
    /// `k`×`k` conv, stride 1 or 2, optional depthwise, ReLU, residual and bias (the head).
    Conv {
        /// Kernel side, 1 or 3.
        k: usize,
        /// 1 or 2.
        stride: usize,
        /// Output channels.
        out: usize,
        /// One filter per channel (`out` = input channels).
        depthwise: bool,
        /// ReLU after BN and residual.
        relu: bool,
        /// A layer of the output's shape added before the ReLU.
        residual: Option<String>,
        /// A conv bias instead of BN (the attention head).
        bias: bool,
    },
    /// Bilinear resampling to the size of layer `to`.
    Upsample {
        /// The layer whose size the output takes.
        to: String,
    },
    /// Channel concatenation in input order.
    Concat,
    /// Sum of two inputs, optional ReLU.
    Add {
        /// ReLU after the sum.
        relu: bool,
    },
    /// `max(x, 0)`.
    Relu,
}

/// The validated JSON config of FORMAT.md §1 (version 1) or §1.1 (version 2).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelConfig {
    /// Config format version, 1 or 2.
    pub version: u32,
    /// Model variant ([`Variant::Graph`] for version 2).
    pub variant: Variant,
    /// Feature channels C: the channels of F (the feature net's last layer).
    pub channels: usize,
    /// Input channels: 1 (gray) or 3 (RGB).
    pub input_channels: usize,
    /// Down-sample factors in the model's order (the attention logits follow this order).
    pub scales: Vec<Scale>,
    /// Residual blocks of the feature net (version 1; 0 for version 2).
    pub feature_blocks: usize,
    /// Residual blocks of the attention net's own part (version 1; 0 without attention and for
    /// version 2).
    pub attention_blocks: usize,
    /// BN epsilon.
    pub bn_eps: f64,
    /// Whether descriptors are L2-normalised (NUMERICS.md §12; version 2 only).
    pub normalize: bool,
    /// The feature list (version 2; empty for version 1).
    pub feature: Vec<LayerSpec>,
    /// The attention list (version 2 with K > 1; empty otherwise).
    pub attention: Vec<LayerSpec>,
}

impl ModelConfig {
    /// Index of the factor 1 in [`ModelConfig::scales`], if present.
    pub fn unit_scale_index(&self) -> Option<usize> {
        self.scales.iter().position(|s| s.is_one())
    }

    /// Channels of the descriptor: `K·C` for concat, `C` otherwise (NUMERICS.md §7).
    pub fn descriptor_channels(&self) -> usize {
        match self.variant.fusion() {
            Fusion::Concat => self.channels * self.scales.len(),
            _ => self.channels,
        }
    }

    /// Parses and validates the JSON text of a config (either version).
    ///
    /// # Errors
    /// [`ModelError::Config`] naming the offending field (and layer).
    pub fn from_json(text: &str) -> Result<Self, ModelError> {
        let cfg_err = |e: serde_json::Error| ModelError::Config(e.to_string());
        let value: Value = serde_json::from_str(text).map_err(cfg_err)?;
        match value.get("version").and_then(Value::as_u64) {
            Some(2) => {
                let raw: RawConfigV2 = serde_json::from_value(value).map_err(cfg_err)?;
                raw.validate()
            }
            _ => {
                let raw: RawConfig = serde_json::from_value(value).map_err(cfg_err)?;
                raw.validate()
            }
        }
    }
}

/// The version-1 config as JSON spells it; unknown fields are ignored (FORMAT.md §1 may grow).
#[derive(Deserialize)]
struct RawConfig {
    format: String,
    version: u32,
    variant: String,
    channels: usize,
    input_channels: usize,
    scales: Vec<f64>,
    feature_blocks: usize,
    attention_blocks: usize,
    #[serde(default = "default_bn_eps")]
    bn_eps: f64,
}

fn default_bn_eps() -> f64 {
    1e-5
}

fn check_format(format: &str) -> Result<(), ModelError> {
    if format != "autoscaler-float" {
        return Err(ModelError::Config(format!(
            "field `format` is {format:?}, expected \"autoscaler-float\""
        )));
    }
    Ok(())
}

fn check_common(input_channels: usize, bn_eps: f64) -> Result<(), ModelError> {
    if input_channels != 1 && input_channels != 3 {
        return Err(ModelError::Config(format!(
            "field `input_channels` is {input_channels}, expected 1 or 3"
        )));
    }
    if !(bn_eps.is_finite() && bn_eps > 0.0) {
        return Err(ModelError::Config(format!(
            "field `bn_eps` is {bn_eps}, expected a positive number"
        )));
    }
    Ok(())
}

/// The factors of field `scales`: each `num/den` with `num, den ≤ 16`, distinct.
fn parse_scales(raw: &[f64]) -> Result<Vec<Scale>, ModelError> {
    let mut scales = Vec::with_capacity(raw.len());
    for &s in raw {
        match Scale::from_f64(s) {
            Some(f) if scales.contains(&f) => {
                return Err(ModelError::Config(format!(
                    "field `scales` lists the factor {s} twice"
                )))
            }
            Some(f) => scales.push(f),
            None => {
                return Err(ModelError::Config(format!(
                    "field `scales`: {s} is not num/den with 1 <= num, den <= 16"
                )))
            }
        }
    }
    Ok(scales)
}

impl RawConfig {
    fn validate(self) -> Result<ModelConfig, ModelError> {
        let bad = |msg: String| Err(ModelError::Config(msg));
        check_format(&self.format)?;
        if self.version != 1 {
            return bad(format!(
                "field `version` is {}, expected 1 or 2",
                self.version
            ));
        }
        let Some(variant) = Variant::from_name(&self.variant) else {
            return bad(format!(
                "unknown variant {:?} (expected single, concat2, x2 or x4)",
                self.variant
            ));
        };
        if !(1..=256).contains(&self.channels) {
            return bad(format!(
                "field `channels` is {}, expected 1..=256",
                self.channels
            ));
        }
        check_common(self.input_channels, self.bn_eps)?;
        if !(1..=8).contains(&self.feature_blocks) {
            return bad(format!(
                "field `feature_blocks` is {}, expected 1..=8",
                self.feature_blocks
            ));
        }
        let scales = parse_scales(&self.scales)?;
        let k = scales.len();
        match variant {
            Variant::Single if scales != [Scale::ONE] => {
                return bad("variant single needs `scales` [1.0]".into())
            }
            Variant::Concat2 if k != 2 => {
                return bad(format!("variant concat2 needs 2 scales, got {k}"))
            }
            Variant::X2 | Variant::X4 if !(2..=4).contains(&k) => {
                return bad(format!(
                    "variant {} needs 2..=4 scales, got {k}",
                    variant.name()
                ))
            }
            Variant::X2 | Variant::X4 if !scales.contains(&Scale::ONE) => {
                return bad(format!(
                    "variant {} needs the factor 1.0 among its scales",
                    variant.name()
                ))
            }
            _ => {}
        }
        if variant.has_attention() {
            if !(1..=8).contains(&self.attention_blocks) {
                return bad(format!(
                    "field `attention_blocks` is {}, expected 1..=8 for variant {}",
                    self.attention_blocks,
                    variant.name()
                ));
            }
        } else if self.attention_blocks != 0 {
            return bad(format!(
                "field `attention_blocks` is {}, expected 0 for variant {}",
                self.attention_blocks,
                variant.name()
            ));
        }
        Ok(ModelConfig {
            version: 1,
            variant,
            channels: self.channels,
            input_channels: self.input_channels,
            scales,
            feature_blocks: self.feature_blocks,
            attention_blocks: self.attention_blocks,
            bn_eps: self.bn_eps,
            normalize: false,
            feature: Vec::new(),
            attention: Vec::new(),
        })
    }
}

/// The version-2 config (FORMAT.md §1.1); unknown top-level fields are ignored, unknown layer
/// keys are not (a misspelt key would silently change the network).
#[derive(Deserialize)]
struct RawConfigV2 {
    format: String,
    #[serde(default = "default_input_channels")]
    input_channels: usize,
    #[serde(default = "default_scales")]
    scales: Vec<f64>,
    #[serde(default = "default_bn_eps")]
    bn_eps: f64,
    #[serde(default)]
    normalize: bool,
    feature: Vec<Value>,
    #[serde(default)]
    attention: Option<Vec<Value>>,
}

fn default_input_channels() -> usize {
    3
}

fn default_scales() -> Vec<f64> {
    vec![1.0]
}

impl RawConfigV2 {
    fn validate(self) -> Result<ModelConfig, ModelError> {
        let bad = |msg: String| Err(ModelError::Config(msg));
        check_format(&self.format)?;
        check_common(self.input_channels, self.bn_eps)?;
        let scales = parse_scales(&self.scales)?;
        let k = scales.len();
        if !(1..=4).contains(&k) {
            return bad(format!("field `scales` has {k} factors, expected 1..=4"));
        }
        let feature = parse_list(&self.feature, "feature")?;
        let channels = list_channels(&feature, "feature", self.input_channels)?;
        let c = channels[feature.len() - 1];
        let attention = match (k, self.attention) {
            (1, None) => Vec::new(),
            (1, Some(a)) if a.is_empty() => Vec::new(),
            (1, Some(_)) => return bad("a one-scale model has no `attention` list".into()),
            (_, None) => return bad(format!("a model with {k} scales needs an `attention` list")),
            (_, Some(a)) => {
                if !scales.contains(&Scale::ONE) {
                    return bad("a multi-scale model needs the factor 1.0 among its scales".into());
                }
                let list = parse_list(&a, "attention")?;
                list_channels(&list, "attention", c)?;
                let head = &list[list.len() - 1];
                let ok = matches!(head.op, LayerOp::Conv { bias: true, out, .. } if out == k);
                if !ok {
                    return bad(format!(
                        "attention.{}: the attention list's last layer is the head, a conv with \
                         \"bias\": true and \"out\": {k} (the number of scales)",
                        head.name
                    ));
                }
                list
            }
        };
        Ok(ModelConfig {
            version: 2,
            variant: Variant::Graph {
                attention: !attention.is_empty(),
            },
            channels: c,
            input_channels: self.input_channels,
            scales,
            feature_blocks: 0,
            attention_blocks: 0,
            bn_eps: self.bn_eps,
            normalize: self.normalize,
            feature,
            attention,
        })
    }
}

/// Parses one layer list: names, ops, keys and their types (references are checked by
/// [`list_channels`]).
fn parse_list(raw: &[Value], list: &str) -> Result<Vec<LayerSpec>, ModelError> {
    if raw.is_empty() {
        return Err(ModelError::Config(format!("`{list}`: empty layer list")));
    }
    raw.iter()
        .enumerate()
        .map(|(i, v)| parse_layer(v, list, i))
        .collect()
}

fn parse_layer(v: &Value, list: &str, index: usize) -> Result<LayerSpec, ModelError> {
    let Some(obj) = v.as_object() else {
        return Err(ModelError::Config(format!(
            "`{list}[{index}]` is not an object"
        )));
    };
    let name = match obj.get("name").and_then(Value::as_str) {
        Some(n) if !n.is_empty() && n != "input" && !n.contains('.') => n.to_string(),
        _ => {
            return Err(ModelError::Config(format!(
                "`{list}[{index}]`: `name` must be a non-empty string other than \"input\", \
                 without '.'"
            )))
        }
    };
    let where_ = format!("{list}.{name}");
    let bad = |msg: String| ModelError::Config(format!("{where_}: {msg}"));
    let op = obj
        .get("op")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("missing string field `op`".into()))?;
    let allowed: &[&str] = match op {
        "conv" => &[
            "k",
            "stride",
            "out",
            "depthwise",
            "relu",
            "residual",
            "bias",
        ],
        "upsample" => &["to"],
        "concat" | "relu" => &[],
        "add" => &["relu"],
        _ => {
            return Err(bad(format!(
                "unknown op {op:?} (expected conv, upsample, concat, add or relu)"
            )))
        }
    };
    if let Some(key) = obj
        .keys()
        .find(|k| !matches!(k.as_str(), "name" | "op" | "in") && !allowed.contains(&k.as_str()))
    {
        return Err(bad(format!("unknown key `{key}` for op {op}")));
    }
    let inputs: Vec<String> = match obj.get("in") {
        Some(Value::String(s)) => vec![s.clone()],
        Some(Value::Array(a)) if op == "concat" || op == "add" => a
            .iter()
            .map(|x| {
                x.as_str()
                    .map(str::to_string)
                    .ok_or_else(|| bad("`in` lists a non-string".into()))
            })
            .collect::<Result<_, _>>()?,
        Some(_) => {
            return Err(bad(
                "`in` must be a layer name (a list for concat, add)".into()
            ))
        }
        None => return Err(bad("missing field `in`".into())),
    };
    let flag = |key: &str| -> Result<bool, ModelError> {
        match obj.get(key) {
            None => Ok(false),
            Some(Value::Bool(b)) => Ok(*b),
            Some(_) => Err(bad(format!("`{key}` must be true or false"))),
        }
    };
    let int = |key: &str, default: Option<u64>| -> Result<usize, ModelError> {
        match obj.get(key) {
            None => default
                .map(|d| d as usize)
                .ok_or_else(|| bad(format!("missing field `{key}`"))),
            Some(v) => v
                .as_u64()
                .map(|n| n as usize)
                .ok_or_else(|| bad(format!("`{key}` must be a non-negative integer"))),
        }
    };
    let name_field = |key: &str| -> Result<Option<String>, ModelError> {
        match obj.get(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.clone())),
            Some(_) => Err(bad(format!("`{key}` must be a layer name"))),
        }
    };
    let op = match op {
        "conv" => {
            let (k, stride) = (int("k", Some(3))?, int("stride", Some(1))?);
            if k != 1 && k != 3 {
                return Err(bad(format!("`k` is {k}, expected 1 or 3")));
            }
            if stride != 1 && stride != 2 {
                return Err(bad(format!("`stride` is {stride}, expected 1 or 2")));
            }
            let out = int("out", None)?;
            if !(1..=256).contains(&out) {
                return Err(bad(format!("`out` is {out}, expected 1..=256")));
            }
            let (relu, bias) = (flag("relu")?, flag("bias")?);
            let residual = name_field("residual")?;
            if bias && (relu || residual.is_some()) {
                return Err(bad(
                    "a conv with a bias (the head) has no relu and no residual".into(),
                ));
            }
            LayerOp::Conv {
                k,
                stride,
                out,
                depthwise: flag("depthwise")?,
                relu,
                residual,
                bias,
            }
        }
        "upsample" => LayerOp::Upsample {
            to: name_field("to")?.ok_or_else(|| bad("missing field `to`".into()))?,
        },
        "concat" => LayerOp::Concat,
        "add" => LayerOp::Add {
            relu: flag("relu")?,
        },
        _ => LayerOp::Relu,
    };
    let arity_ok = match op {
        LayerOp::Add { .. } => inputs.len() == 2,
        LayerOp::Concat => !inputs.is_empty() && obj.get("in").is_some_and(Value::is_array),
        _ => inputs.len() == 1,
    };
    if !arity_ok {
        return Err(bad(match op {
            LayerOp::Add { .. } => "add's `in` is a list of two layers".into(),
            LayerOp::Concat => "concat's `in` is a non-empty list of layers".into(),
            _ => "`in` names one layer".into(),
        }));
    }
    Ok(LayerSpec { name, inputs, op })
}

/// Checks the references of a list (inputs and residuals name earlier layers or `input`,
/// upsample `to` names another layer of the list or `input`) and channel rules (depthwise keeps
/// them, residual and add match); returns every layer's output channels.
fn list_channels(
    layers: &[LayerSpec],
    list: &str,
    c_input: usize,
) -> Result<Vec<usize>, ModelError> {
    let mut channels: Vec<usize> = Vec::with_capacity(layers.len());
    for (i, l) in layers.iter().enumerate() {
        let bad = |msg: String| ModelError::Config(format!("{list}.{}: {msg}", l.name));
        if layers[..i].iter().any(|e| e.name == l.name) {
            return Err(bad("duplicate layer name".into()));
        }
        let earlier = |n: &str| -> Option<usize> {
            if n == "input" {
                Some(c_input)
            } else {
                layers[..i]
                    .iter()
                    .position(|e| e.name == n)
                    .map(|j| channels[j])
            }
        };
        let mut ins = Vec::with_capacity(l.inputs.len());
        for n in &l.inputs {
            ins.push(
                earlier(n).ok_or_else(|| {
                    bad(format!("input {n:?} is not an earlier layer or \"input\""))
                })?,
            );
        }
        let c_in = ins[0];
        let c = match &l.op {
            LayerOp::Conv {
                out,
                depthwise,
                residual,
                ..
            } => {
                if *depthwise && *out != c_in {
                    return Err(bad(format!(
                        "a depthwise conv has `out` = its input's channels ({c_in}), not {out}"
                    )));
                }
                if let Some(r) = residual {
                    match earlier(r) {
                        Some(rc) if rc == *out => {}
                        Some(rc) => {
                            return Err(bad(format!(
                                "residual {r:?} has {rc} channels, the conv {out}"
                            )))
                        }
                        None => {
                            return Err(bad(format!(
                                "residual {r:?} is not an earlier layer or \"input\""
                            )))
                        }
                    }
                }
                *out
            }
            LayerOp::Upsample { to } => {
                let known = to == "input" || layers.iter().any(|e| &e.name == to);
                if !known || to == &l.name {
                    return Err(bad(format!(
                        "upsample `to` {to:?} must name another layer of `{list}` or \"input\""
                    )));
                }
                c_in
            }
            LayerOp::Concat => ins.iter().sum(),
            LayerOp::Add { .. } => {
                if ins[1] != c_in {
                    return Err(bad(format!(
                        "add's inputs have {c_in} and {} channels",
                        ins[1]
                    )));
                }
                c_in
            }
            LayerOp::Relu => c_in,
        };
        if !(1..=256).contains(&c) {
            return Err(bad(format!("{c} output channels, expected 1..=256")));
        }
        channels.push(c);
    }
    Ok(channels)
}

/// A convolution with BN folded in (NUMERICS.md §4, §11): `y[o] = bias[o] + Σ w·x`.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv {
    /// Kernel side: 3 (zero padding 1) or 1.
    pub kernel: usize,
    /// 1 or 2: output size `ceil(n/stride)`, output pixel `o` reads `stride·o − pad + t`.
    pub stride: usize,
    /// One filter per channel: output channel `c` reads input channel `c` only.
    pub depthwise: bool,
    /// Input channels.
    pub in_channels: usize,
    /// Output channels (= input channels when depthwise).
    pub out_channels: usize,
    /// Weights, `[out][ky][kx][in]` (depthwise: `[out][ky][kx]`), the order of the quantized
    /// blob (FORMAT.md §2, §2.1).
    pub weights: Vec<f32>,
    /// Bias per output channel.
    pub bias: Vec<f32>,
}

impl Conv {
    /// Weights per output channel: `k·k·in` (depthwise `k·k`).
    pub fn taps_per_channel(&self) -> usize {
        let per = if self.depthwise { 1 } else { self.in_channels };
        self.kernel * self.kernel * per
    }

    /// Weights of output channel `o`, `[ky][kx][in]` (depthwise `[ky][kx]`).
    pub fn channel_weights(&self, o: usize) -> &[f32] {
        let n = self.taps_per_channel();
        &self.weights[o * n..(o + 1) * n]
    }
}

/// Which net an op belongs to: the feature net runs on every pyramid level, the attention net
/// once, on F_1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// The feature net (NUMERICS.md §4, §11); its input is the pyramid level.
    Feature,
    /// The attention net's own part (NUMERICS.md §6, §11); its input is F_1.
    Attention,
}

/// Where an op reads a tensor from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Src {
    /// The net's input: the pyramid level (feature net) or F_1 (attention net).
    Input,
    /// Op `.0` of [`Network::ops`] (an earlier op of the same net).
    Op(usize),
}

/// What an op computes (NUMERICS.md §11).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpKind {
    /// Conv `layer` of [`Network::convs`] (its index in the blob's layer table).
    Conv {
        /// Index into [`Network::convs`].
        layer: usize,
        /// Added after BN, before the ReLU.
        residual: Option<Src>,
        /// ReLU at the end.
        relu: bool,
    },
    /// `max(x, 0)`; the int8 output keeps the input's `(s, z)`.
    Relu,
    /// Bilinear resampling (§3) to the size of `to`; keeps the input's `(s, z)`.
    Upsample {
        /// The tensor whose map size the output takes.
        to: Src,
    },
    /// Channel concatenation of the inputs, in order.
    Concat,
    /// Sum of two inputs.
    Add {
        /// ReLU after the sum.
        relu: bool,
    },
}

/// One node of the network.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Op {
    /// `feature.L` / `attention.L` (version 2: the layer name; version 1: `stem`,
    /// `feature.{i}.conv{1,2}`, `attention.relu`, `attention.{j}.conv{1,2}`, `attention.head`).
    pub name: String,
    /// Its net.
    pub net: Net,
    /// What it computes.
    pub kind: OpKind,
    /// Its inputs: one, or two for add, one or more for concat.
    pub inputs: Vec<Src>,
    /// Output channels.
    pub channels: usize,
}

impl Op {
    /// Whether the int8 output has its own calibrated `(s, z)` (conv, concat, add), rather than
    /// its input's (relu, upsample; NUMERICS.md §11).
    pub fn is_calibrated(&self) -> bool {
        matches!(
            self.kind,
            OpKind::Conv { .. } | OpKind::Concat | OpKind::Add { .. }
        )
    }

    /// Whether the int8 output is clamped at its zero point (NUMERICS.md §8).
    pub fn relu_output(&self) -> bool {
        matches!(
            self.kind,
            OpKind::Conv { relu: true, .. } | OpKind::Add { relu: true } | OpKind::Relu
        )
    }

    /// Every tensor the op reads: inputs, residual, upsample target.
    pub fn references(&self) -> Vec<Src> {
        let mut r = self.inputs.clone();
        match self.kind {
            OpKind::Conv {
                residual: Some(s), ..
            } => r.push(s),
            OpKind::Upsample { to } => r.push(to),
            _ => {}
        }
        r
    }
}

/// The network as one list of ops: the feature ops, then the attention ops, each referring only
/// to earlier ops of its own net (or the net's input). Convs are numbered in op order.
#[derive(Debug, Clone, PartialEq)]
pub struct Network {
    /// Ops in topological order.
    pub ops: Vec<Op>,
    /// The BN-folded convs, in op order (the blob's layer table).
    pub convs: Vec<Conv>,
    /// The op whose output is F (the feature net's last op).
    pub features: usize,
    /// The attention head (the attention net's last op, a conv with K outputs), if any.
    pub head: Option<usize>,
}

impl Network {
    /// The conv ops, in layer-table order: `(op index, conv)`.
    pub fn conv_ops(&self) -> impl Iterator<Item = (usize, &Conv)> + '_ {
        self.ops
            .iter()
            .enumerate()
            .filter_map(|(i, op)| match op.kind {
                OpKind::Conv { layer, .. } => Some((i, &self.convs[layer])),
                _ => None,
            })
    }

    /// Channels of a source as op `op` of net `net` sees it (`input_channels`: the net's input).
    pub fn src_channels(&self, src: Src, input_channels: usize) -> usize {
        match src {
            Src::Input => input_channels,
            Src::Op(j) => self.ops[j].channels,
        }
    }

    /// The version-1 layout (FORMAT.md §2's layer order, NUMERICS.md §4, §6): stem; feature
    /// block i conv1 (ReLU), conv2 (+ block input, ReLU but in the last block); with attention,
    /// ReLU(F_1), the attention blocks the same way, and the 1×1 head with bias. `convs` are in
    /// that order.
    pub fn from_blocks(
        feature_blocks: usize,
        attention_blocks: usize,
        head: bool,
        channels: usize,
        scales: usize,
        convs: Vec<Conv>,
    ) -> Self {
        let mut ops = Vec::new();
        let mut layer = 0;
        let mut conv = |ops: &mut Vec<Op>, name: String, net, input, residual, relu, c| {
            ops.push(Op {
                name,
                net,
                kind: OpKind::Conv {
                    layer,
                    residual,
                    relu,
                },
                inputs: vec![input],
                channels: c,
            });
            layer += 1;
            Src::Op(ops.len() - 1)
        };
        let c = channels;
        let mut x = conv(
            &mut ops,
            "stem".into(),
            Net::Feature,
            Src::Input,
            None,
            true,
            c,
        );
        for i in 0..feature_blocks {
            let last = i + 1 == feature_blocks;
            let y = conv(
                &mut ops,
                format!("feature.{i}.conv1"),
                Net::Feature,
                x,
                None,
                true,
                c,
            );
            let n = format!("feature.{i}.conv2");
            x = conv(&mut ops, n, Net::Feature, y, Some(x), !last, c);
        }
        let features = ops.len() - 1;
        let mut head_op = None;
        if head {
            ops.push(Op {
                name: "attention.relu".into(),
                net: Net::Attention,
                kind: OpKind::Relu,
                inputs: vec![Src::Input],
                channels: c,
            });
            let mut x = Src::Op(ops.len() - 1);
            for j in 0..attention_blocks {
                let last = j + 1 == attention_blocks;
                let n1 = format!("attention.{j}.conv1");
                let y = conv(&mut ops, n1, Net::Attention, x, None, true, c);
                let n2 = format!("attention.{j}.conv2");
                x = conv(&mut ops, n2, Net::Attention, y, Some(x), !last, c);
            }
            conv(
                &mut ops,
                "attention.head".into(),
                Net::Attention,
                x,
                None,
                false,
                scales,
            );
            head_op = Some(ops.len() - 1);
        }
        Network {
            ops,
            convs,
            features,
            head: head_op,
        }
    }
}

/// What happens after a layer's conv (FORMAT.md §2 layer flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LayerRole {
    /// ReLU after the conv (and after the residual sum).
    pub relu: bool,
    /// A residual is added before the ReLU.
    pub residual: bool,
    /// Part of the attention net's own part (computed at factor 1 only).
    pub attention: bool,
}

/// A loaded, validated, BN-folded float model.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatModel {
    /// The config it was loaded with.
    pub config: ModelConfig,
    /// The network every consumer walks.
    pub net: Network,
}

impl FloatModel {
    /// Loads `config_path` (JSON) and `weights_path` (safetensors).
    ///
    /// # Errors
    /// [`ModelError::Io`] when a file cannot be read, otherwise as [`FloatModel::from_bytes`].
    pub fn load(weights_path: &Path, config_path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(config_path)
            .map_err(|e| ModelError::Io(format!("{}: {e}", config_path.display())))?;
        let config = ModelConfig::from_json(&text)?;
        let bytes = std::fs::read(weights_path)
            .map_err(|e| ModelError::Io(format!("{}: {e}", weights_path.display())))?;
        Self::from_bytes(config, &bytes)
    }

    /// Builds the model from a validated config and the bytes of a safetensors file.
    ///
    /// # Errors
    /// [`ModelError::Weights`] for an unreadable safetensors file; [`ModelError::Tensor`] naming
    /// the tensor that is missing, has a dtype other than F32, the wrong shape, non-finite values
    /// or a negative running variance; [`ModelError::Config`] for a version-2 graph whose
    /// upsample targets form a cycle.
    pub fn from_bytes(config: ModelConfig, bytes: &[u8]) -> Result<Self, ModelError> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| ModelError::Weights(format!("not a safetensors file: {e}")))?;
        let net = if config.version == 2 {
            graph_network(&config, &st)?
        } else {
            block_network(&config, &st)?
        };
        Ok(FloatModel { config, net })
    }

    /// Every conv in blob order with its role.
    pub fn layers(&self) -> Vec<(&Conv, LayerRole)> {
        self.net
            .ops
            .iter()
            .filter_map(|op| match op.kind {
                OpKind::Conv {
                    layer,
                    residual,
                    relu,
                } => Some((
                    &self.net.convs[layer],
                    LayerRole {
                        relu,
                        residual: residual.is_some(),
                        attention: op.net == Net::Attention,
                    },
                )),
                _ => None,
            })
            .collect()
    }

    /// Names of the convs in blob order (the op names).
    pub fn layer_names(&self) -> Vec<String> {
        self.net
            .ops
            .iter()
            .filter(|op| matches!(op.kind, OpKind::Conv { .. }))
            .map(|op| op.name.clone())
            .collect()
    }
}

/// The version-1 network with its tensors (FORMAT.md §1).
fn block_network(config: &ModelConfig, st: &SafeTensors) -> Result<Network, ModelError> {
    let c = config.channels;
    let eps = config.bn_eps;
    let cbn = |conv: &str, bn: &str, c_in| {
        let spec = ConvSpec {
            k: 3,
            stride: 1,
            c_in,
            out: c,
            depthwise: false,
            bias: false,
        };
        load_conv(st, conv, Some(bn), &spec, eps)
    };
    let mut convs = vec![cbn("stem.conv", "stem.bn", config.input_channels)?];
    for (net, n) in [
        ("feature", config.feature_blocks),
        ("attention", config.attention_blocks),
    ] {
        for i in 0..n {
            for j in 1..=2 {
                let p = format!("{net}.blocks.{i}");
                convs.push(cbn(&format!("{p}.conv{j}"), &format!("{p}.bn{j}"), c)?);
            }
        }
    }
    let head = config.variant.has_attention();
    if head {
        let k = config.scales.len();
        let spec = ConvSpec {
            k: 1,
            stride: 1,
            c_in: c,
            out: k,
            depthwise: false,
            bias: true,
        };
        convs.push(load_conv(st, "attention.head", None, &spec, eps)?);
    }
    Ok(Network::from_blocks(
        config.feature_blocks,
        config.attention_blocks,
        head,
        c,
        config.scales.len(),
        convs,
    ))
}

/// The version-2 network (FORMAT.md §1.1): each list in an order where every reference —
/// upsample targets included, which the JSON may name before they are defined — is earlier
/// (the JSON order wherever it already is), feature ops first.
fn graph_network(config: &ModelConfig, st: &SafeTensors) -> Result<Network, ModelError> {
    let mut ops: Vec<Op> = Vec::new();
    let mut convs = Vec::new();
    let mut features = 0;
    let mut head = None;
    let lists = [
        (
            Net::Feature,
            "feature",
            &config.feature,
            config.input_channels,
        ),
        (
            Net::Attention,
            "attention",
            &config.attention,
            config.channels,
        ),
    ];
    for (net, list, layers, c_input) in lists {
        if layers.is_empty() {
            continue;
        }
        let channels = list_channels(layers, list, c_input)?;
        let order = reference_order(layers, list)?;
        let base = ops.len();
        let mut index: Vec<usize> = vec![usize::MAX; layers.len()];
        for (pos, &i) in order.iter().enumerate() {
            index[i] = base + pos;
        }
        let src = |n: &str| -> Src {
            if n == "input" {
                Src::Input
            } else {
                // list_channels and reference_order checked that every name exists.
                let i = layers.iter().position(|l| l.name == n).unwrap_or(0);
                Src::Op(index[i])
            }
        };
        for &i in &order {
            let l = &layers[i];
            let inputs: Vec<Src> = l.inputs.iter().map(|n| src(n)).collect();
            let kind = match &l.op {
                LayerOp::Conv {
                    k,
                    stride,
                    out,
                    depthwise,
                    relu,
                    residual,
                    bias,
                } => {
                    let c_in = match inputs[0] {
                        Src::Input => c_input,
                        Src::Op(j) => ops[j].channels,
                    };
                    let spec = ConvSpec {
                        k: *k,
                        stride: *stride,
                        c_in,
                        out: *out,
                        depthwise: *depthwise,
                        bias: *bias,
                    };
                    let prefix = format!("{list}.{}", l.name);
                    let bn = format!("{prefix}.bn");
                    let conv = format!("{prefix}.conv");
                    let bn = (!bias).then_some(bn.as_str());
                    convs.push(load_conv(st, &conv, bn, &spec, config.bn_eps)?);
                    OpKind::Conv {
                        layer: convs.len() - 1,
                        residual: residual.as_deref().map(src),
                        relu: *relu,
                    }
                }
                LayerOp::Upsample { to } => OpKind::Upsample { to: src(to) },
                LayerOp::Concat => OpKind::Concat,
                LayerOp::Add { relu } => OpKind::Add { relu: *relu },
                LayerOp::Relu => OpKind::Relu,
            };
            ops.push(Op {
                name: format!("{list}.{}", l.name),
                net,
                kind,
                inputs,
                channels: channels[i],
            });
        }
        let last = index[layers.len() - 1];
        match net {
            Net::Feature => features = last,
            Net::Attention => head = Some(last),
        }
    }
    Ok(Network {
        ops,
        convs,
        features,
        head,
    })
}

/// A stable topological order of a layer list with upsample targets as dependencies: the
/// earliest layer (JSON order) whose references are all placed comes next.
fn reference_order(layers: &[LayerSpec], list: &str) -> Result<Vec<usize>, ModelError> {
    let pos = |n: &str| layers.iter().position(|l| l.name == n);
    let deps: Vec<Vec<usize>> = layers
        .iter()
        .map(|l| {
            let mut d: Vec<&str> = l.inputs.iter().map(String::as_str).collect();
            match &l.op {
                LayerOp::Conv {
                    residual: Some(r), ..
                } => d.push(r),
                LayerOp::Upsample { to } => d.push(to),
                _ => {}
            }
            d.into_iter().filter_map(pos).collect()
        })
        .collect();
    let mut placed = vec![false; layers.len()];
    let mut order = Vec::with_capacity(layers.len());
    while order.len() < layers.len() {
        let next = (0..layers.len()).find(|&i| !placed[i] && deps[i].iter().all(|&d| placed[d]));
        let Some(i) = next else {
            let stuck = (0..layers.len()).find(|&i| !placed[i]).unwrap_or(0);
            return Err(ModelError::Config(format!(
                "{list}.{}: its size depends on itself (upsample `to` cycle)",
                layers[stuck].name
            )));
        };
        placed[i] = true;
        order.push(i);
    }
    // The feature list's last layer is F, the attention list's the head: they must stay last.
    if order.last() != Some(&(layers.len() - 1)) {
        let last = &layers[layers.len() - 1].name;
        return Err(ModelError::Config(format!(
            "{list}.{last}: the last layer must not be an upsample target of an earlier layer"
        )));
    }
    Ok(order)
}

/// Shape of a conv to load.
struct ConvSpec {
    k: usize,
    stride: usize,
    c_in: usize,
    out: usize,
    depthwise: bool,
    bias: bool,
}

/// Loads a conv and, without `bias`, its BN `bn`, folded in f64 (NUMERICS.md §4):
/// `w' = w·γ/sqrt(σ²+ε)`, `b' = β − μ·γ/sqrt(σ²+ε)`, each rounded once to f32; with `bias`
/// (no BN) weights and bias are taken as they are. Weights go from PyTorch's
/// `[out][in/groups][ky][kx]` to the blob's `[out][ky][kx][in/groups]`.
fn load_conv(
    st: &SafeTensors,
    conv: &str,
    bn: Option<&str>,
    s: &ConvSpec,
    eps: f64,
) -> Result<Conv, ModelError> {
    let per = if s.depthwise { 1 } else { s.c_in };
    let kk = s.k * s.k;
    let w = read_f32(st, &format!("{conv}.weight"), &[s.out, per, s.k, s.k])?;
    let (scale, bias): (Vec<f64>, Vec<f32>) = match bn {
        Some(bn) => {
            let gamma = read_f32(st, &format!("{bn}.weight"), &[s.out])?;
            let beta = read_f32(st, &format!("{bn}.bias"), &[s.out])?;
            let mean = read_f32(st, &format!("{bn}.running_mean"), &[s.out])?;
            let var_name = format!("{bn}.running_var");
            let var = read_f32(st, &var_name, &[s.out])?;
            if let Some(v) = var.iter().find(|v| **v < 0.0) {
                return Err(ModelError::Tensor {
                    name: var_name,
                    problem: format!("holds a negative variance {v}"),
                });
            }
            (0..s.out)
                .map(|o| {
                    let k = f64::from(gamma[o]) / (f64::from(var[o]) + eps).sqrt();
                    (k, (f64::from(beta[o]) - f64::from(mean[o]) * k) as f32)
                })
                .unzip()
        }
        None => {
            let b = if s.bias {
                read_f32(st, &format!("{conv}.bias"), &[s.out])?
            } else {
                vec![0.0; s.out]
            };
            (vec![1.0; s.out], b)
        }
    };
    let mut weights = vec![0f32; s.out * kk * per];
    for o in 0..s.out {
        for i in 0..per {
            for t in 0..kk {
                let src = (o * per + i) * kk + t;
                weights[(o * kk + t) * per + i] = (f64::from(w[src]) * scale[o]) as f32;
            }
        }
    }
    Ok(Conv {
        kernel: s.k,
        stride: s.stride,
        depthwise: s.depthwise,
        in_channels: s.c_in,
        out_channels: s.out,
        weights,
        bias,
    })
}

/// Reads tensor `name` as f32, checking dtype, shape and finiteness.
fn read_f32(st: &SafeTensors, name: &str, shape: &[usize]) -> Result<Vec<f32>, ModelError> {
    let err = |problem: String| ModelError::Tensor {
        name: name.to_string(),
        problem,
    };
    let view = st
        .tensor(name)
        .map_err(|_| err("is missing from the weights file".into()))?;
    if view.dtype() != Dtype::F32 {
        return Err(err(format!("has dtype {:?}, expected F32", view.dtype())));
    }
    if view.shape() != shape {
        return Err(err(format!(
            "has shape {:?}, expected {:?}",
            view.shape(),
            shape
        )));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(err(format!("holds a non-finite value {v}")));
    }
    Ok(values)
}

/// Why a float model could not be loaded. `Display` is one line naming the problem.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelError {
    /// A file could not be read.
    Io(String),
    /// The JSON config is malformed or inconsistent.
    Config(String),
    /// The weights file is not a valid safetensors file.
    Weights(String),
    /// A tensor is missing or wrong.
    Tensor {
        /// Tensor name (FORMAT.md §1).
        name: String,
        /// What is wrong with it.
        problem: String,
    },
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io(m) => write!(f, "cannot read {m}"),
            Self::Config(m) => write!(f, "config: {m}"),
            Self::Weights(m) => write!(f, "weights: {m}"),
            Self::Tensor { name, problem } => write!(f, "weights: tensor `{name}` {problem}"),
        }
    }
}

impl std::error::Error for ModelError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_reduce_to_small_fractions() {
        assert_eq!(Scale::from_f64(0.5), Some(Scale { num: 1, den: 2 }));
        assert_eq!(Scale::from_f64(1.5), Some(Scale { num: 3, den: 2 }));
        assert_eq!(Scale::from_f64(2.0), Some(Scale { num: 2, den: 1 }));
        assert_eq!(Scale::from_f64(1.0 / 3.0), Some(Scale { num: 1, den: 3 }));
        assert_eq!(Scale::from_f64(0.01), None);
        assert_eq!(Scale::from_f64(17.0), None);
        assert_eq!(Scale::from_f64(f64::NAN), None);
        assert_eq!(Scale::from_f64(-1.0), None);
    }

    fn config_json(variant: &str, scales: &str, att: usize) -> String {
        format!(
            r#"{{"format":"autoscaler-float","version":1,"variant":"{variant}","channels":8,
            "input_channels":3,"scales":{scales},"feature_blocks":5,"attention_blocks":{att},
            "bn_eps":1e-5}}"#
        )
    }

    #[test]
    fn config_validation_names_the_field() {
        let ok = ModelConfig::from_json(&config_json("x4", "[0.5,1.0,1.5,2.0]", 4)).unwrap();
        assert_eq!(ok.variant, Variant::X4);
        assert_eq!(ok.unit_scale_index(), Some(1));
        let e = ModelConfig::from_json(&config_json("x8", "[1.0]", 0)).unwrap_err();
        assert!(e.to_string().contains("unknown variant \"x8\""), "{e}");
        let e = ModelConfig::from_json(&config_json("x2", "[2.0,3.0]", 4)).unwrap_err();
        assert!(e.to_string().contains("factor 1.0"), "{e}");
        let e = ModelConfig::from_json(&config_json("single", "[1.0]", 2)).unwrap_err();
        assert!(e.to_string().contains("attention_blocks"), "{e}");
        let e = ModelConfig::from_json(&config_json("concat2", "[1.0,1.0]", 0)).unwrap_err();
        assert!(e.to_string().contains("twice"), "{e}");
        let e = ModelConfig::from_json(r#"{"format":"autoscaler-float","version":1}"#).unwrap_err();
        assert!(e.to_string().contains("missing field `variant`"), "{e}");
    }

    fn v2(feature: &str, extra: &str) -> Result<ModelConfig, ModelError> {
        ModelConfig::from_json(&format!(
            r#"{{"format":"autoscaler-float","version":2,"input_channels":3,{extra}
            "feature":[{feature}]}}"#
        ))
    }

    #[test]
    fn version_2_configs_validate_with_the_layer_named() {
        let ok = v2(
            r#"{"name":"a","op":"conv","in":"input","k":3,"stride":2,"out":4,"relu":true},
               {"name":"u","op":"upsample","in":"a","to":"b"},
               {"name":"b","op":"conv","in":"input","k":1,"out":4},
               {"name":"c","op":"concat","in":["u","b"]}"#,
            "",
        )
        .unwrap();
        assert_eq!(ok.version, 2);
        assert_eq!(ok.channels, 8);
        assert_eq!(ok.variant, Variant::Graph { attention: false });
        let cases = [
            (
                r#"{"name":"a","op":"conv","in":"input","out":4,"kk":3}"#,
                "",
                "unknown key `kk`",
            ),
            (
                r#"{"name":"a","op":"pool","in":"input"}"#,
                "",
                "unknown op \"pool\"",
            ),
            (
                r#"{"name":"a","op":"conv","in":"x","out":4}"#,
                "",
                "feature.a: input \"x\"",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4,"k":5}"#,
                "",
                "`k` is 5",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4,"depthwise":true}"#,
                "",
                "depthwise",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4,"residual":"input"}"#,
                "",
                "residual \"input\" has 3 channels",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4},
                   {"name":"a","op":"relu","in":"a"}"#,
                "",
                "duplicate",
            ),
            (
                r#"{"name":"a","op":"add","in":["input"]}"#,
                "",
                "list of two",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4}"#,
                r#""scales":[1.0,2.0],"#,
                "attention",
            ),
            (
                r#"{"name":"a","op":"conv","in":"input","out":4}"#,
                r#""scales":[1.0,2.0],"attention":[{"name":"h","op":"conv","in":"input","k":1,"out":3,"bias":true}],"#,
                "attention.h: the attention list's last layer is the head",
            ),
        ];
        for (feature, extra, want) in cases {
            let e = v2(feature, extra).unwrap_err().to_string();
            assert!(e.contains(want), "{e} (wanted {want})");
        }
    }

    #[test]
    fn upsample_targets_named_later_are_ordered_first_and_cycles_are_errors() {
        let layers =
            |f: &str| parse_list(&serde_json::from_str::<Vec<Value>>(f).unwrap(), "feature");
        let l = layers(
            r#"[{"name":"u","op":"upsample","in":"input","to":"b"},
                {"name":"b","op":"conv","in":"input","out":4,"stride":2},
                {"name":"c","op":"concat","in":["u","input"]}]"#,
        )
        .unwrap();
        assert_eq!(reference_order(&l, "feature").unwrap(), vec![1, 0, 2]);
        let l = layers(
            r#"[{"name":"u","op":"upsample","in":"input","to":"v"},
                {"name":"v","op":"upsample","in":"u","to":"u"}]"#,
        )
        .unwrap();
        let e = reference_order(&l, "feature").unwrap_err().to_string();
        assert!(e.contains("cycle"), "{e}");
    }

    #[test]
    fn version_1_is_spelt_out_as_one_op_list() {
        let conv = |ci, co, k| Conv {
            kernel: k,
            stride: 1,
            depthwise: false,
            in_channels: ci,
            out_channels: co,
            weights: vec![0.0; co * k * k * ci],
            bias: vec![0.0; co],
        };
        let mut convs = vec![conv(3, 8, 3)];
        convs.extend((0..6).map(|_| conv(8, 8, 3)));
        convs.push(conv(8, 2, 1));
        let net = Network::from_blocks(2, 1, true, 8, 2, convs);
        let names: Vec<&str> = net.ops.iter().map(|o| o.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "stem",
                "feature.0.conv1",
                "feature.0.conv2",
                "feature.1.conv1",
                "feature.1.conv2",
                "attention.relu",
                "attention.0.conv1",
                "attention.0.conv2",
                "attention.head"
            ]
        );
        assert_eq!(net.features, 4);
        assert_eq!(net.head, Some(8));
        // conv2 adds its block input; the nets' last blocks have no final ReLU.
        assert_eq!(
            net.ops[4].kind,
            OpKind::Conv {
                layer: 4,
                residual: Some(Src::Op(2)),
                relu: false
            }
        );
        assert_eq!(net.ops[5].inputs, vec![Src::Input]);
        assert_eq!(
            net.ops[7].kind,
            OpKind::Conv {
                layer: 6,
                residual: Some(Src::Op(5)),
                relu: false
            }
        );
        assert_eq!(net.ops[8].channels, 2);
    }
}

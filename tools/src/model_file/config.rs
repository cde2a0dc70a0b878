//! The config file: model variants, scales, and the version-1 config (FORMAT.md §1).

use super::*;
use serde::Deserialize;
use serde_json::Value;

/// The model variants of FORMAT.md §1, and the version-2 graph models of §1.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigVariant {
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

impl ConfigVariant {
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
pub struct ScaleFactor {
    /// Numerator.
    pub num: u32,
    /// Denominator.
    pub den: u32,
}

impl ScaleFactor {
    /// The factor 1.
    pub const ONE: ScaleFactor = ScaleFactor { num: 1, den: 1 };

    /// The reduced fraction `num/den` with `num, den ≤ 16` equal to `s` within 1e-9, if any.
    pub fn from_f64(s: f64) -> Option<Self> {
        if !(s.is_finite() && s > 0.0) {
            return None;
        }
        // The smallest denominator first gives the reduced fraction.
        (1..=16u32).find_map(|den| {
            let num = (s * f64::from(den)).round();
            let ok = (1.0..=16.0).contains(&num) && (num / f64::from(den) - s).abs() <= 1e-9;
            ok.then_some(ScaleFactor {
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
    /// Model variant ([`ConfigVariant::Graph`] for version 2).
    pub variant: ConfigVariant,
    /// Feature channels C: the channels of F (the feature net's last layer).
    pub channels: usize,
    /// Input channels: 1 (gray) or 3 (RGB).
    pub input_channels: usize,
    /// Down-sample factors in the model's order (the attention logits follow this order).
    pub scales: Vec<ScaleFactor>,
    /// Residual blocks of the feature net (version 1; 0 for version 2).
    pub feature_blocks: usize,
    /// Residual blocks of the attention net's own part (version 1; 0 without attention and for
    /// version 2).
    pub attention_blocks: usize,
    /// BN epsilon.
    pub bn_eps: f64,
    /// Whether descriptors are L2-normalised (NUMERICS.md §12; version 2 only).
    pub normalize: bool,
    /// The input normalisation before the pyramid (NUMERICS.md §13; version 2 only).
    pub input_norm: InputNorm,
    /// The int8 rounding of the unit descriptors (NUMERICS.md §12; normalising version 2).
    pub norm_rounding: NormRounding,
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
        // The version picks the schema, so an unknown one is named before either schema's
        // fields are (without a number, the version-1 schema names the field).
        match value.get("version").and_then(Value::as_u64) {
            Some(2) => {
                let raw: RawConfigV2 = serde_json::from_value(value).map_err(cfg_err)?;
                raw.validate()
            }
            Some(1) | None => {
                let raw: RawConfig = serde_json::from_value(value).map_err(cfg_err)?;
                raw.validate()
            }
            Some(v) => Err(ModelError::Config(format!(
                "field `version` is {v}, expected 1 or 2"
            ))),
        }
    }
}

/// The version-1 config as JSON spells it; unknown fields are ignored (FORMAT.md §1 may grow).
#[derive(Deserialize)]
pub(super) struct RawConfig {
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

pub(super) fn default_bn_eps() -> f64 {
    1e-5
}

pub(super) fn check_format(format: &str) -> Result<(), ModelError> {
    if format != "autoscaler-float" {
        return Err(ModelError::Config(format!(
            "field `format` is {format:?}, expected \"autoscaler-float\""
        )));
    }
    Ok(())
}

pub(super) fn check_common(input_channels: usize, bn_eps: f64) -> Result<(), ModelError> {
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
pub(super) fn parse_scales(raw: &[f64]) -> Result<Vec<ScaleFactor>, ModelError> {
    let mut scales = Vec::with_capacity(raw.len());
    for &s in raw {
        match ScaleFactor::from_f64(s) {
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
    pub(super) fn validate(self) -> Result<ModelConfig, ModelError> {
        let bad = |msg: String| Err(ModelError::Config(msg));
        check_format(&self.format)?;
        if self.version != 1 {
            return bad(format!(
                "field `version` is {}, expected 1 or 2",
                self.version
            ));
        }
        let Some(variant) = ConfigVariant::from_name(&self.variant) else {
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
            ConfigVariant::Single if scales != [ScaleFactor::ONE] => {
                return bad("variant single needs `scales` [1.0]".into())
            }
            ConfigVariant::Concat2 if k != 2 => {
                return bad(format!("variant concat2 needs 2 scales, got {k}"))
            }
            ConfigVariant::X2 | ConfigVariant::X4 if !(2..=4).contains(&k) => {
                return bad(format!(
                    "variant {} needs 2..=4 scales, got {k}",
                    variant.name()
                ))
            }
            ConfigVariant::X2 | ConfigVariant::X4 if !scales.contains(&ScaleFactor::ONE) => {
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
            input_norm: InputNorm::None,
            norm_rounding: NormRounding::Nearest,
            feature: Vec::new(),
            attention: Vec::new(),
        })
    }
}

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

use autoscaler::format::{InputNorm, NormRounding};
use safetensors::SafeTensors;

mod config;
mod layers;
mod network;
mod rewrite;

pub use config::{ConfigVariant, Fusion, LayerOp, LayerSpec, ModelConfig, ScaleFactor};
pub use network::{Conv, FloatOp, FloatOpKind, LayerFlags, Network, Src, SubNet};

// Used here and, through their `use super::*`, by the submodules.
use config::{check_common, check_format, default_bn_eps, parse_scales};
use layers::{list_channels, RawConfigV2};
use network::{block_network, graph_network};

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
    pub fn layers(&self) -> Vec<(&Conv, LayerFlags)> {
        self.net
            .ops
            .iter()
            .filter_map(|op| match op.kind {
                FloatOpKind::Conv {
                    layer,
                    residual,
                    relu,
                } => Some((
                    &self.net.convs[layer],
                    LayerFlags {
                        relu,
                        residual: residual.is_some(),
                        attention: op.net == SubNet::Attention,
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
            .filter(|op| matches!(op.kind, FloatOpKind::Conv { .. }))
            .map(|op| op.name.clone())
            .collect()
    }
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
    use super::layers::parse_list;
    use super::network::reference_order;
    use super::*;
    use serde_json::Value;

    #[test]
    fn scales_reduce_to_small_fractions() {
        assert_eq!(
            ScaleFactor::from_f64(0.5),
            Some(ScaleFactor { num: 1, den: 2 })
        );
        assert_eq!(
            ScaleFactor::from_f64(1.5),
            Some(ScaleFactor { num: 3, den: 2 })
        );
        assert_eq!(
            ScaleFactor::from_f64(2.0),
            Some(ScaleFactor { num: 2, den: 1 })
        );
        assert_eq!(
            ScaleFactor::from_f64(1.0 / 3.0),
            Some(ScaleFactor { num: 1, den: 3 })
        );
        assert_eq!(ScaleFactor::from_f64(0.01), None);
        assert_eq!(ScaleFactor::from_f64(17.0), None);
        assert_eq!(ScaleFactor::from_f64(f64::NAN), None);
        assert_eq!(ScaleFactor::from_f64(-1.0), None);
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
        assert_eq!(ok.variant, ConfigVariant::X4);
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
    fn input_norm_image_is_read_and_one_the_engine_lacks_is_refused_not_ignored() {
        let conv = r#"{"name":"a","op":"conv","in":"input","k":3,"out":4}"#;
        assert_eq!(v2(conv, "").unwrap().input_norm, InputNorm::None);
        assert_eq!(
            v2(conv, r#""input_norm":"none","#).unwrap().input_norm,
            InputNorm::None
        );
        let image = v2(conv, r#""input_norm":"image","#).unwrap();
        assert_eq!(image.input_norm, InputNorm::Image);
        for bad in ["local", "Image", ""] {
            let e = v2(conv, &format!(r#""input_norm":"{bad}","#)).unwrap_err();
            assert!(
                e.to_string()
                    .contains(&format!("field `input_norm` is \"{bad}\"")),
                "{e}"
            );
        }
    }

    #[test]
    fn normalize_rounding_is_read_and_needs_normalize() {
        let conv = r#"{"name":"a","op":"conv","in":"input","k":3,"out":4}"#;
        assert_eq!(v2(conv, "").unwrap().norm_rounding, NormRounding::Nearest);
        let with = |extra: &str| v2(conv, extra);
        let exact = with(r#""normalize":true,"normalize_rounding":"norm-exact","#).unwrap();
        assert_eq!(exact.norm_rounding, NormRounding::NormExact);
        let near = with(r#""normalize":true,"normalize_rounding":"nearest","#).unwrap();
        assert_eq!(near.norm_rounding, NormRounding::Nearest);
        let e = with(r#""normalize_rounding":"norm-exact","#).unwrap_err();
        assert!(e.to_string().contains("needs \"normalize\": true"), "{e}");
        let e = with(r#""normalize":true,"normalize_rounding":"exact","#).unwrap_err();
        assert!(
            e.to_string()
                .contains("field `normalize_rounding` is \"exact\""),
            "{e}"
        );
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
        assert_eq!(ok.variant, ConfigVariant::Graph { attention: false });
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
            FloatOpKind::Conv {
                layer: 4,
                residual: Some(Src::Op(2)),
                relu: false
            }
        );
        assert_eq!(net.ops[5].inputs, vec![Src::Input]);
        assert_eq!(
            net.ops[7].kind,
            FloatOpKind::Conv {
                layer: 6,
                residual: Some(Src::Op(5)),
                relu: false
            }
        );
        assert_eq!(net.ops[8].channels, 2);
    }
}

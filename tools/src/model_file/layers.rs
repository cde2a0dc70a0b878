//! The version-2 config's layer lists (FORMAT.md §1.1, NUMERICS.md §11).

use super::*;
use serde::Deserialize;
use serde_json::Value;

/// The version-2 config (FORMAT.md §1.1); unknown top-level fields are ignored, unknown layer
/// keys are not (a misspelt key would silently change the network).
#[derive(Deserialize)]
pub(super) struct RawConfigV2 {
    format: String,
    #[serde(default = "default_input_channels")]
    input_channels: usize,
    #[serde(default = "default_scales")]
    scales: Vec<f64>,
    #[serde(default = "default_bn_eps")]
    bn_eps: f64,
    #[serde(default)]
    normalize: bool,
    /// NUMERICS.md §13: `"none"` (absent) or `"image"`; `"local"`, which training also knows,
    /// is refused rather than converted as if it were absent.
    #[serde(default)]
    input_norm: Option<String>,
    /// NUMERICS.md §12's int8 rounding of a normalising model: `"nearest"` (absent: every
    /// config before the norm correction, so their blobs keep their bytes) or `"norm-exact"`.
    #[serde(default)]
    normalize_rounding: Option<String>,
    feature: Vec<Value>,
    #[serde(default)]
    attention: Option<Vec<Value>>,
}

pub(super) fn default_input_channels() -> usize {
    3
}

pub(super) fn default_scales() -> Vec<f64> {
    vec![1.0]
}

impl RawConfigV2 {
    pub(super) fn validate(self) -> Result<ModelConfig, ModelError> {
        let bad = |msg: String| Err(ModelError::Config(msg));
        check_format(&self.format)?;
        check_common(self.input_channels, self.bn_eps)?;
        let input_norm = match self.input_norm.as_deref() {
            None | Some("none") => InputNorm::None,
            Some("image") => InputNorm::Image,
            Some(norm) => {
                return bad(format!(
                    "field `input_norm` is {norm:?}: the engine implements NUMERICS.md §13's \
                     \"none\" and \"image\" (the local variant lost its A/B and is not in it)"
                ))
            }
        };
        let norm_rounding = match (self.normalize_rounding.as_deref(), self.normalize) {
            (None | Some("nearest"), _) => NormRounding::Nearest,
            (Some("norm-exact"), true) => NormRounding::NormExact,
            (Some("norm-exact"), false) => {
                return bad("field `normalize_rounding` needs \"normalize\": true".into())
            }
            (Some(r), _) => {
                return bad(format!(
                    "field `normalize_rounding` is {r:?}, expected \"nearest\" or \"norm-exact\""
                ))
            }
        };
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
                if !scales.contains(&ScaleFactor::ONE) {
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
            variant: ConfigVariant::Graph {
                attention: !attention.is_empty(),
            },
            channels: c,
            input_channels: self.input_channels,
            scales,
            feature_blocks: 0,
            attention_blocks: 0,
            bn_eps: self.bn_eps,
            normalize: self.normalize,
            input_norm,
            norm_rounding,
            feature,
            attention,
        })
    }
}

/// Parses one layer list: names, ops, keys and their types (references are checked by
/// [`list_channels`]).
pub(super) fn parse_list(raw: &[Value], list: &str) -> Result<Vec<LayerSpec>, ModelError> {
    if raw.is_empty() {
        return Err(ModelError::Config(format!("`{list}`: empty layer list")));
    }
    raw.iter()
        .enumerate()
        .map(|(i, v)| parse_layer(v, list, i))
        .collect()
}

pub(super) fn parse_layer(v: &Value, list: &str, index: usize) -> Result<LayerSpec, ModelError> {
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
pub(super) fn list_channels(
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

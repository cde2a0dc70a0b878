//! `convert-weights`' loader of float models: the JSON config (`ModelConfig::from_json`) and
//! the safetensors weights (`FloatModel::from_bytes`), each fuzzed against the other's
//! committed test model (the first byte picks which), then the layer walk every converter
//! pass uses.
#![no_main]

use autoscaler_tools::model_file::{FloatModel, ModelConfig};
use libfuzzer_sys::fuzz_target;

const CONFIG: &str = include_str!("../../tests/data/random/random-graph-c8.json");
const WEIGHTS: &[u8] = include_bytes!("../../tests/data/random/random-graph-c8.safetensors");

fuzz_target!(|data: &[u8]| {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    let model = if which % 2 == 0 {
        let Ok(text) = std::str::from_utf8(bytes) else {
            return;
        };
        let Ok(config) = ModelConfig::from_json(text) else {
            return;
        };
        FloatModel::from_bytes(config, WEIGHTS)
    } else {
        let config = ModelConfig::from_json(CONFIG).expect("the committed config");
        FloatModel::from_bytes(config, bytes)
    };
    if let Ok(model) = model {
        let _ = model.layers();
        let _ = model.layer_names();
    }
});

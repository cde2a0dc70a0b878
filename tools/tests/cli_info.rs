//! `autoscaler info`: a model's cost figures from the blob, through the engine's planner.

mod cli_support;

use cli_support::*;

fn root(path: &str) -> String {
    repo().join(path).to_string_lossy().into_owned()
}

#[test]
fn info_reports_the_shipped_x4() {
    let blob = root("model-weights/autoscaler-x4-c32.asq");
    let out = assert_ok(&autoscaler(&["info", "--model", &blob, "--json"]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["format_version"], 2);
    assert_eq!(v["variant"], "attention");
    assert_eq!(v["ops"], 21);
    assert_eq!(v["layers"], 20);
    assert_eq!(v["flash_bytes"], std::fs::metadata(&blob).unwrap().len());
    // 1 + 2·5 + 2·4 convs 3×3 32→32 (the stem 3→32) and a 1×1 head 32→4, weights + biases.
    let convs = 9 * 3 * 32 + 18 * 9 * 32 * 32 + 32 * 4;
    assert_eq!(v["params"], (convs + 19 * 32 + 4) as u64);
    // The 604 k MACs per pixel (NUMERICS.md §11's counting rule).
    assert_eq!(v["macs_per_pixel"].as_f64().unwrap().round(), 603_511.0);
    assert_eq!(v["scratch_16"], 234_284);
    let table = assert_ok(&autoscaler(&["info", "--model", &blob]));
    assert!(table.contains("MACs per pixel        603511"), "{table}");
}

#[test]
fn info_of_a_graph_model_and_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let blob = dir.join("graph.asq");
    let convert = std::process::Command::new(env!("CARGO_BIN_EXE_convert-weights"))
        .args([
            "--weights",
            &root("tests/data/random/random-graph-c8.safetensors"),
            "--config",
            &root("tests/data/random/random-graph-c8.json"),
            "--calibration",
            &root("tests/data/calibration"),
            "--output",
        ])
        .arg(&blob)
        .output()
        .unwrap();
    assert!(
        convert.status.success(),
        "{}",
        String::from_utf8_lossy(&convert.stderr)
    );
    let out = assert_ok(&autoscaler(&[
        "info",
        "--model",
        blob.to_str().unwrap(),
        "--json",
    ]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["format_version"], 2);
    assert_eq!(v["normalized"], true);
    assert_eq!(v["input_norm"], "none");
    assert_eq!(v["norm_rounding"], "nearest");
    assert_eq!(v["ops"], 14);

    let missing = dir.join("missing.asq");
    assert_fails_with(
        &autoscaler(&["info", "--model", missing.to_str().unwrap()]),
        "missing.asq",
    );
    let junk = dir.join("junk.asq");
    std::fs::write(&junk, b"not a model").unwrap();
    assert_fails_with(
        &autoscaler(&["info", "--model", junk.to_str().unwrap()]),
        "model junk",
    );
}

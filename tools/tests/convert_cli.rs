//! `convert-weights` as a user runs it: determinism of the written bytes and the bad-input
//! cases (one-line error naming the problem, exit status ≠ 0, no output file left behind).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn random_model(name: &str) -> (PathBuf, PathBuf) {
    let dir = repo().join("tests/data/random");
    (
        dir.join(format!("{name}.safetensors")),
        dir.join(format!("{name}.json")),
    )
}

fn calibration_dir() -> PathBuf {
    repo().join("tests/data/calibration")
}

fn convert(weights: &Path, config: &Path, calibration: &[&Path], output: &Path) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_convert-weights"));
    cmd.arg("--weights")
        .arg(weights)
        .arg("--config")
        .arg(config)
        .arg("--output")
        .arg(output)
        .arg("--calibration");
    for c in calibration {
        cmd.arg(c);
    }
    cmd.output().expect("run convert-weights")
}

/// The run failed with one stderr line that contains every `needle`, and left no file at
/// `output` nor any temporary file beside it.
fn assert_failed(out: &Output, output: &Path, needles: &[&str]) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "succeeded; stderr: {stderr}");
    assert_eq!(
        stderr.trim_end().lines().count(),
        1,
        "not one line: {stderr}"
    );
    assert!(stderr.starts_with("convert-weights: error: "), "{stderr}");
    for n in needles {
        assert!(stderr.contains(n), "{stderr:?} does not mention {n:?}");
    }
    assert!(!output.exists(), "{} left behind", output.display());
    if let Some(dir) = output.parent().filter(|d| d.is_dir()) {
        let leftovers: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    }
}

/// Writes a copy of the x2 model's weights with `edit` applied to the tensor list.
fn edited_weights(
    dir: &Path,
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>),
) -> PathBuf {
    let (w, _) = random_model("random-x2-c8");
    let bytes = std::fs::read(w).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    edit(&mut tensors);
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let path = dir.join("edited.safetensors");
    safetensors::serialize_to_file(views, None, &path).unwrap();
    path
}

#[test]
fn same_inputs_give_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (w, c) = random_model("random-x4-c8");
    let (a, b) = (dir.path().join("a.asq"), dir.path().join("b.asq"));
    for out in [&a, &b] {
        let r = convert(&w, &c, &[&calibration_dir()], out);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let stdout = String::from_utf8_lossy(&r.stdout);
        assert!(stdout.contains("feature.4.conv2"), "{stdout}");
        assert!(stdout.contains("attention.head"), "{stdout}");
    }
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(ba, bb);
    autoscaler::Model::parse(&ba).unwrap();
}

#[test]
fn report_json_has_every_layer() {
    let dir = tempfile::tempdir().unwrap();
    let (w, c) = random_model("random-single-c8");
    let out = dir.path().join("m.asq");
    let report = dir.path().join("report.json");
    let r = Command::new(env!("CARGO_BIN_EXE_convert-weights"))
        .args([
            "--weights",
            w.to_str().unwrap(),
            "--config",
            c.to_str().unwrap(),
        ])
        .args([
            "--output",
            out.to_str().unwrap(),
            "--report",
            report.to_str().unwrap(),
        ])
        .args(["--clipping", "minmax", "--eval-images"])
        .arg(repo().join("tests/data/images/coffee.png"))
        .arg("--calibration")
        .arg(calibration_dir().join("rocket.png"))
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(v["layers"].as_array().unwrap().len(), 11);
    assert_eq!(v["clipping"], "minmax");
    assert_eq!(v["calibration_images"], 1);
    let eval = &v["eval_fidelity"];
    assert_eq!(eval["images"].as_array().unwrap().len(), 1);
    // One calibration image covers coffee's activation ranges poorly: measured 0.976 here
    // (the three calibration images give 0.9995, tools/tests/convert_int8_fidelity.rs).
    assert!(eval["mean_cosine"].as_f64().unwrap() > 0.95, "{eval}");
    assert!(eval["attention_mean_abs_error"].is_null());
    assert!(v["calibration_fidelity"]["mean_cosine"].as_f64().unwrap() > 0.99);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        stdout.contains("on 1 evaluation images: mean descriptor cosine"),
        "{stdout}"
    );
    for l in v["layers"].as_array().unwrap() {
        // min/max clipping: the chosen SQNR is the min/max one.
        assert_eq!(l["sqnr_db"], l["minmax_sqnr_db"]);
        assert!(l["sqnr_db"].as_f64().unwrap() > 20.0, "{l}");
    }
}

/// The shipped MCU model's three decoder convs are split by default (NUMERICS.md §11), each
/// named on stdout and in the report; `--as-trained` keeps the graph and writes another blob.
#[test]
fn decoder_convs_are_split_unless_as_trained() {
    let dir = tempfile::tempdir().unwrap();
    let model = repo().join("model-weights/autoscaler-mcu-c32");
    let run = |extra: &[&str], name: &str| {
        let out = dir.path().join(format!("{name}.asq"));
        let report = dir.path().join(format!("{name}.json"));
        let r = Command::new(env!("CARGO_BIN_EXE_convert-weights"))
            .arg("--weights")
            .arg(model.with_extension("safetensors"))
            .arg("--config")
            .arg(model.with_extension("json"))
            .arg("--output")
            .arg(&out)
            .arg("--report")
            .arg(&report)
            .arg("--calibration")
            .arg(calibration_dir().join("rocket.png"))
            .args(extra)
            .output()
            .unwrap();
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        let stdout = String::from_utf8_lossy(&r.stdout).into_owned();
        (std::fs::read(&out).unwrap(), v, stdout)
    };
    let (split, report, stdout) = run(&[], "split");
    let rewrites = report["rewrites"].as_array().unwrap();
    assert_eq!(rewrites.len(), 3, "{rewrites:?}");
    for conv in ["feature.d1", "feature.d0", "feature.f"] {
        assert!(
            stdout.contains(&format!("rewrite: {conv}: 1x1 over concat")),
            "{stdout}"
        );
    }
    let names: Vec<&str> = report["layers"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"feature.f.low") && !names.contains(&"feature.cat"),
        "{names:?}"
    );
    let (kept, report, stdout) = run(&["--as-trained"], "kept");
    assert!(report["rewrites"].as_array().unwrap().is_empty());
    assert!(!stdout.contains("rewrite:"), "{stdout}");
    assert_ne!(split, kept);
}

#[test]
fn missing_tensor_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let w = edited_weights(dir.path(), |t| {
        t.retain(|x| x.0 != "feature.blocks.3.bn2.running_var")
    });
    let (_, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["feature.blocks.3.bn2.running_var", "missing"]);
}

#[test]
fn wrong_shape_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let w = edited_weights(dir.path(), |t| {
        let x = t
            .iter_mut()
            .find(|x| x.0 == "attention.head.weight")
            .unwrap();
        x.2 = vec![x.2[0], x.2[1] / 2, 2, 1];
    });
    let (_, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(
        &r,
        &out,
        &[
            "attention.head.weight",
            "shape [2, 4, 2, 1]",
            "[2, 8, 1, 1]",
        ],
    );
}

#[test]
fn wrong_dtype_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let w = edited_weights(dir.path(), |t| {
        let x = t.iter_mut().find(|x| x.0 == "stem.bn.weight").unwrap();
        x.1 = Dtype::I32;
    });
    let (_, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["stem.bn.weight", "dtype I32"]);
}

#[test]
fn unknown_variant_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (w, c) = random_model("random-x2-c8");
    let text = std::fs::read_to_string(c)
        .unwrap()
        .replace("\"x2\"", "\"x3\"");
    let c2 = dir.path().join("m.json");
    std::fs::write(&c2, text).unwrap();
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c2, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["unknown variant \"x3\""]);
}

/// A config version other than 1 or 2 is named as such, whichever schema the rest of the file
/// follows (the version picks the schema; no version is read as another).
#[test]
fn unknown_config_version_is_named() {
    let dir = tempfile::tempdir().unwrap();
    for (name, version) in [("random-x2-c8", 1), ("random-graph-c8", 2)] {
        let (w, c) = random_model(name);
        let text = std::fs::read_to_string(c).unwrap();
        let from = format!("\"version\": {version}");
        assert!(text.contains(&from), "{name}: no {from}");
        let c2 = dir.path().join(format!("{name}.json"));
        std::fs::write(&c2, text.replace(&from, "\"version\": 3")).unwrap();
        let out = dir.path().join(format!("{name}.asq"));
        let r = convert(&w, &c2, &[&calibration_dir()], &out);
        assert_failed(&r, &out, &["field `version` is 3, expected 1 or 2"]);
    }
}

#[test]
fn empty_calibration_set_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    std::fs::write(empty.join("notes.txt"), "not an image").unwrap();
    let (w, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&empty], &out);
    assert_failed(&r, &out, &["calibration set is empty"]);
}

#[test]
fn unreadable_image_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\nthis is not really a png").unwrap();
    let (w, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir(), &bad], &out);
    assert_failed(&r, &out, &["broken.png"]);
    let missing = dir.path().join("nope.png");
    let r = convert(&w, &c, &[&missing], &out);
    assert_failed(&r, &out, &["nope.png"]);
}

#[test]
fn unwritable_output_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (w, c) = random_model("random-x2-c8");
    let out = dir.path().join("no-such-dir").join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["no-such-dir"]);
}

#[test]
fn missing_weights_file_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let (_, c) = random_model("random-x2-c8");
    let w = dir.path().join("absent.safetensors");
    let out = dir.path().join("m.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["absent.safetensors"]);
}

#[test]
fn non_finite_and_negative_variance_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let (_, c) = random_model("random-x2-c8");
    let out = dir.path().join("m.asq");
    let w = edited_weights(dir.path(), |t| {
        let x = t
            .iter_mut()
            .find(|x| x.0 == "feature.blocks.1.conv1.weight")
            .unwrap();
        x.3[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(&r, &out, &["feature.blocks.1.conv1.weight", "non-finite"]);
    let w = edited_weights(dir.path(), |t| {
        let x = t
            .iter_mut()
            .find(|x| x.0 == "attention.blocks.0.bn1.running_var")
            .unwrap();
        x.3[..4].copy_from_slice(&(-1.0f32).to_le_bytes());
    });
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert_failed(
        &r,
        &out,
        &["attention.blocks.0.bn1.running_var", "negative variance"],
    );
}

#[test]
fn gray_model_converts_from_rgb_calibration_images() {
    let dir = tempfile::tempdir().unwrap();
    let (w, c) = random_model("random-x2-c8-gray");
    let out = dir.path().join("gray.asq");
    let r = convert(&w, &c, &[&calibration_dir()], &out);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let blob = std::fs::read(&out).unwrap();
    let m = autoscaler::Model::parse(&blob).unwrap();
    assert_eq!(m.input(), autoscaler::InputKind::Gray);
}

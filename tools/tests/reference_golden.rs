//! Golden test of the f32 reference against PyTorch eval-mode tensors exported by
//! `tools/train/export.py` (tests/data/random/*.golden.safetensors).
//!
//! Metric, per golden tensor (descriptors, and attention for attention variants):
//! `max_i |ref_i − torch_i| / max(max_i |torch_i|, 1e-6) ≤ 1e-4`, i.e. the largest absolute
//! error over all elements relative to the largest magnitude of the PyTorch tensor (issue 4:
//! "within 1e-4 relative, max over elements").

use std::path::PathBuf;

use autoscaler_tools::model_file::FloatModel;
use autoscaler_tools::reference::{Reference, ReferenceImage};
use safetensors::{Dtype, SafeTensors};

const TOLERANCE: f64 = 1e-4;
const MODELS: [&str; 5] = [
    "random-single-c8",
    "random-concat2-c8",
    "random-x2-c8",
    "random-x2-c8-gray",
    "random-x4-c8",
];

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/random")
}

fn f32s(st: &SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("golden tensor {name}"));
    assert_eq!(t.dtype(), Dtype::F32, "{name}");
    let v = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    (t.shape().to_vec(), v)
}

/// `max |a − b| / max(max |b|, 1e-6)`.
fn relative_max_error(ours: &[f32], torch: &[f32]) -> f64 {
    assert_eq!(ours.len(), torch.len());
    let err = ours
        .iter()
        .zip(torch)
        .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs())
        .fold(0.0, f64::max);
    let scale = torch
        .iter()
        .map(|b| f64::from(*b).abs())
        .fold(0.0, f64::max);
    err / scale.max(1e-6)
}

/// Runs the reference on `{prefix}.image` of every prefix and compares descriptors and attention
/// with the golden tensors; returns (tensors checked, worst error).
fn check(
    name: &str,
    reference: &Reference<'_>,
    golden: &SafeTensors,
    prefixes: &[String],
) -> (usize, f64) {
    let (mut checked, mut worst) = (0, 0f64);
    for stem in prefixes {
        let img = golden.tensor(&format!("{stem}.image")).unwrap();
        assert_eq!(img.dtype(), Dtype::U8);
        let (h, w, c) = (img.shape()[0], img.shape()[1], img.shape()[2]);
        let out = reference
            .run(ReferenceImage {
                width: w,
                height: h,
                channels: c,
                pixels: img.data(),
            })
            .unwrap();
        let (shape, want) = f32s(golden, &format!("{stem}.descriptors"));
        let d = &out.descriptors;
        assert_eq!(shape, [d.height, d.width, d.channels], "{name}/{stem}");
        let e = relative_max_error(&d.data, &want);
        println!("{name} {stem} descriptors: relative max error {e:.3e}");
        assert!(e <= TOLERANCE, "{name}/{stem} descriptors: {e:.3e}");
        worst = worst.max(e);
        checked += 1;
        let att_name = format!("{stem}.attention");
        match (&out.attention, golden.tensor(&att_name).is_ok()) {
            (Some(a), true) => {
                let (shape, want) = f32s(golden, &att_name);
                assert_eq!(shape, [a.height, a.width, a.channels], "{name}/{stem}");
                let e = relative_max_error(&a.data, &want);
                println!("{name} {stem} attention: relative max error {e:.3e}");
                assert!(e <= TOLERANCE, "{name}/{stem} attention: {e:.3e}");
                worst = worst.max(e);
                checked += 1;
            }
            (None, false) => {}
            (ours, theirs) => panic!(
                "{name}/{stem}: attention present in reference {} vs golden {theirs}",
                ours.is_some()
            ),
        }
    }
    (checked, worst)
}

fn load_random(name: &str) -> FloatModel {
    let dir = data_dir();
    FloatModel::load(
        &dir.join(format!("{name}.safetensors")),
        &dir.join(format!("{name}.json")),
    )
    .unwrap()
}

/// The images of export.py's golden files (tests/data/images: 64×48, 48×40, 37×29).
#[test]
fn reference_matches_pytorch_golden_tensors() {
    let (mut checked, mut worst) = (0, 0f64);
    for name in MODELS {
        let model = load_random(name);
        let reference = Reference::new(&model);
        let bytes = std::fs::read(data_dir().join(format!("{name}.golden.safetensors"))).unwrap();
        let golden = SafeTensors::deserialize(&bytes).unwrap();
        let mut stems: Vec<String> = golden
            .names()
            .iter()
            .filter_map(|n| n.strip_suffix(".image").map(str::to_string))
            .collect();
        stems.sort();
        assert!(!stems.is_empty(), "{name}: no golden images");
        let (c, w) = check(name, &reference, &golden, &stems);
        checked += c;
        worst = worst.max(w);
    }
    println!("{checked} tensors checked, worst relative max error {worst:.3e}");
    assert_eq!(checked, 3 * 5 + 3 * 3);
}

/// Tiny and odd sizes (1×1 … 11×13, random pixels), where pyramid rounding, bilinear borders and
/// 1-pixel maps matter (tools/tests/data/make_odd_sizes_golden.py).
#[test]
fn reference_matches_pytorch_at_odd_sizes() {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/odd-sizes.golden.safetensors");
    let bytes = std::fs::read(path).unwrap();
    let golden = SafeTensors::deserialize(&bytes).unwrap();
    let (mut checked, mut worst) = (0, 0f64);
    for name in ["random-x4-c8", "random-concat2-c8", "random-x2-c8-gray"] {
        let model = load_random(name);
        let reference = Reference::new(&model);
        let mut prefixes: Vec<String> = golden
            .names()
            .iter()
            .filter(|n| n.starts_with(&format!("{name}/")))
            .filter_map(|n| n.strip_suffix(".image").map(str::to_string))
            .collect();
        prefixes.sort();
        assert_eq!(prefixes.len(), 6, "{name}");
        let (c, w) = check(name, &reference, &golden, &prefixes);
        checked += c;
        worst = worst.max(w);
    }
    println!("{checked} tensors checked, worst relative max error {worst:.3e}");
    assert_eq!(checked, 6 * (2 + 1 + 2));
}

/// The version-2 test model `random-graph-c8` (FORMAT.md §1.1; every op kind of NUMERICS.md
/// §11: stride-2, depthwise and 1×1 convs, residual, upsample to a layer named later in the
/// JSON, concat, add with ReLU, relu, a stride-4 attention net whose logits are upsampled, and
/// §12 normalisation) on random images of tiny and odd sizes (1×1 … 17×24, where stride-2 maps
/// are ceil(n/2) and upsampling goes back to n ∈ {2m − 1, 2m}). Same metric as above.
#[test]
fn reference_matches_pytorch_on_the_graph_model() {
    let name = "random-graph-c8";
    let model = load_random(name);
    assert_eq!(model.config.version, 2);
    let reference = Reference::new(&model);
    let bytes = std::fs::read(data_dir().join(format!("{name}.golden.safetensors"))).unwrap();
    let golden = SafeTensors::deserialize(&bytes).unwrap();
    let mut stems: Vec<String> = golden
        .names()
        .iter()
        .filter_map(|n| n.strip_suffix(".image").map(str::to_string))
        .collect();
    stems.sort();
    assert_eq!(stems.len(), 7, "{name}");
    let (checked, worst) = check(name, &reference, &golden, &stems);
    println!("{checked} tensors checked, worst relative max error {worst:.3e}");
    assert_eq!(checked, 7 * 2);
}

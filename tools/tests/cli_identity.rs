//! Model identity of descriptor files (FORMAT.md §3.1): `extract` writes the sidecar with the
//! model's name and digest, and `match` refuses two `.npy` maps of different models.

mod cli_support;

use cli_support::*;

use autoscaler_tools::identity::{read_identified, sha256, sidecar_path, Provenance};
use autoscaler_tools::npy::read_descriptors;

fn extract(model: &str, out: &std::path::Path) {
    let blob = repo().join("model-weights").join(model);
    assert_ok(&autoscaler(&[
        "-q",
        "extract",
        test_image("astronaut.png").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--model",
        blob.to_str().unwrap(),
    ]));
}

#[test]
fn extract_writes_the_models_identity_beside_the_npy() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.npy");
    extract("autoscaler-mcu-c32.asq", &out);
    assert_eq!(files_in(dir.path()), ["a.npy", "a.npy.json"]);
    let (map, provenance) = read_identified(&out).unwrap();
    let Provenance::Known(sidecar) = provenance else {
        panic!("{provenance:?}")
    };
    let blob = std::fs::read(repo().join("model-weights/autoscaler-mcu-c32.asq")).unwrap();
    assert_eq!(sidecar.model.name, "autoscaler-mcu-c32");
    assert_eq!(sidecar.model.digest, sha256(&blob));
    assert_eq!(sidecar.shape, [48, 64, 32]);
    assert_eq!(sidecar.dtype, "int8");
    assert_eq!(sidecar.npy_sha256, sha256(&std::fs::read(&out).unwrap()));
    assert_eq!(read_descriptors(&out).unwrap(), map);
}

#[test]
fn match_refuses_npy_maps_of_different_models_with_equal_channels() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    extract("autoscaler-mcu-c32.asq", &a);
    extract("autoscaler-x4-c32.asq", &b);
    let matches = dir.path().join("m.csv");
    let out = autoscaler(&[
        "match",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "-o",
        matches.to_str().unwrap(),
    ]);
    assert_fails_with(&out, "descriptors of different models cannot be matched");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("autoscaler-mcu-c32 (sha256:")
            && stderr.contains("autoscaler-x4-c32 (sha256:"),
        "{stderr}"
    );
    assert!(!matches.exists());

    // The same blob under another name is the same model.
    let renamed = dir.path().join("renamed.asq");
    std::fs::copy(repo().join("model-weights/autoscaler-x4-c32.asq"), &renamed).unwrap();
    let c = dir.path().join("c.npy");
    assert_ok(&autoscaler(&[
        "-q",
        "extract",
        test_image("astronaut.png").to_str().unwrap(),
        "-o",
        c.to_str().unwrap(),
        "--model",
        renamed.to_str().unwrap(),
    ]));
    let out = autoscaler(&["match", b.to_str().unwrap(), c.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && !stderr.contains("warning"),
        "{stderr}"
    );
}

#[test]
fn a_missing_or_stale_sidecar_on_one_side_is_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.npy"), dir.path().join("b.npy"));
    extract("autoscaler-mcu-c32.asq", &a);
    // B: the same picture but one pixel, so its descriptors (and .npy bytes) differ a little.
    let mut picture = image::open(test_image("astronaut.png")).unwrap().to_rgb8();
    picture.put_pixel(10, 10, image::Rgb([255, 0, 0]));
    let png = dir.path().join("b.png");
    picture.save(&png).unwrap();
    let blob = repo().join("model-weights/autoscaler-mcu-c32.asq");
    assert_ok(&autoscaler(&[
        "-q",
        "extract",
        png.to_str().unwrap(),
        "-o",
        b.to_str().unwrap(),
        "--model",
        blob.to_str().unwrap(),
    ]));
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let run = || {
        let out = autoscaler(&["match", a.to_str().unwrap(), b.to_str().unwrap()]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    assert!(!run().contains("warning"));
    // A sidecar that describes another file (here a.npy's beside b.npy) is stale, not trusted.
    std::fs::copy(sidecar_path(&a), sidecar_path(&b)).unwrap();
    let stderr = run();
    assert!(
        stderr.contains("b.npy carries no model identity") && stderr.contains("another version"),
        "{stderr}"
    );
    std::fs::remove_file(sidecar_path(&b)).unwrap();
    let stderr = run();
    assert!(stderr.contains("no sidecar"), "{stderr}");
    // Neither has one (files from elsewhere): matched as before, silently.
    std::fs::remove_file(sidecar_path(&a)).unwrap();
    assert!(!run().contains("warning"));
}

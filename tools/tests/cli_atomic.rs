//! Atomic outputs (issue 41): every kind of file the CLI writes is killed (SIGKILL) in the
//! middle of its write, through the `AUTOSCALER_TEST_PAUSE_WRITE` hook of `atomic.rs`, which
//! pauses after the temporary file is written and before the rename; the target must then be
//! the old file, or absent when there was none.

mod cli_support;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use autoscaler_tools::atomic::PAUSE_ENV;
use cli_support::{assert_ok, autoscaler, random_blob, test_image};

/// Runs `autoscaler args` until it pauses writing `target`, and kills it there.
fn kill_while_writing(args: &[String], target: &Path) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_autoscaler"))
        .args(args)
        .env(PAUSE_ENV, target)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run autoscaler");
    let marker = format!("autoscaler-test: paused writing {}", target.display());
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let mut seen = Vec::new();
    for line in stderr.lines() {
        let line = line.unwrap();
        if line == marker {
            child.kill().unwrap();
            child.wait().unwrap();
            return;
        }
        seen.push(line);
    }
    let status = child.wait().unwrap();
    panic!(
        "never paused on {}: {status}, stderr {seen:?}",
        target.display()
    );
}

/// For each output of `args` (a command line writing every path of `targets`): with an old
/// file there, a kill mid-write leaves the old bytes; with none, no file. The command itself
/// must succeed when not killed.
fn check_outputs(args: &[String], targets: &[PathBuf]) {
    for target in targets {
        let dir = target.parent().unwrap();
        for old in [Some(b"old content".as_slice()), None] {
            for t in targets {
                let _ = std::fs::remove_file(t);
            }
            if let Some(old) = old {
                std::fs::write(target, old).unwrap();
            }
            kill_while_writing(args, target);
            match old {
                Some(old) => assert_eq!(std::fs::read(target).unwrap(), old, "{target:?}"),
                None => assert!(!target.exists(), "{target:?} left behind"),
            }
            let temporary = std::fs::read_dir(dir)
                .unwrap()
                .filter_map(Result::ok)
                .any(|e| e.file_name().to_string_lossy().starts_with(".autoscaler-"));
            assert!(temporary, "the kill came while the temporary file existed");
        }
    }
    assert_ok(&autoscaler(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
    ));
    for target in targets {
        assert_ne!(std::fs::read(target).unwrap(), b"old content", "{target:?}");
    }
}

fn s(p: &Path) -> String {
    p.to_str().unwrap().to_string()
}

#[test]
fn extract_outputs_survive_a_kill_mid_write() {
    let dir = tempfile::tempdir().unwrap();
    let (npy, attention) = (dir.path().join("a.npy"), dir.path().join("att.png"));
    let args = [
        "extract".into(),
        s(&test_image("chelsea.png")),
        "-o".into(),
        s(&npy),
        "--attention".into(),
        s(&attention),
        "--model".into(),
        s(random_blob()),
    ];
    check_outputs(
        &args,
        &[npy.clone(), dir.path().join("a.npy.json"), attention],
    );
}

#[test]
fn match_and_flow_outputs_survive_a_kill_mid_write() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name);
    let a = test_image("chelsea.png");
    let model = ["--model".to_string(), s(random_blob())];
    for matches in ["m.csv", "m.json"] {
        let mut args: Vec<String> = vec!["match".into(), s(&a), s(&a), "-o".into(), s(&d(matches))];
        args.extend([
            "--flo".into(),
            s(&d("m.flo")),
            "--viz".into(),
            s(&d("m.png")),
        ]);
        args.extend(model.clone());
        args.extend(["--step".into(), "2".into()]);
        check_outputs(&args, &[d(matches), d("m.flo"), d("m.png")]);
    }
    for flow in ["f.flo", "f.png"] {
        let mut args: Vec<String> = vec!["flow".into(), s(&a), s(&a), "-o".into(), s(&d(flow))];
        args.extend(["--viz".into(), s(&d("fv.png"))]);
        args.extend(model.clone());
        check_outputs(&args, &[d(flow), d("fv.png")]);
    }
}

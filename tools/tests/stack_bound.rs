//! Issue 41 item 4, "Bounded stack": every public entry point of the engine (parse, scratch
//! sizing, planning, preparation, every extraction entry point and schedule, the conv kernels
//! this CPU runs, prepared and unprepared) and the tools' library entry points (extraction,
//! local and whole-image matching, flow) runs on a thread of 64 KiB of stack, with the same
//! result as on the main thread's. docs/RELIABILITY.md ("Bounded stack") has the measured
//! figures (`tools/scripts/stack.sh`).
//!
//! The bound is for optimised builds (`cargo test --release`, README's test command, which CI
//! runs: 4–5 s), as the engine ships. An unoptimised build keeps every temporary in its own
//! stack slot, so its frames are not the shipped ones, and its 350 runs take 4 minutes there:
//! the tests are ignored in debug builds. A stack overflow aborts the test process: that is
//! the failure.

mod stack_entries;

/// The bound of issue 41 item 4.
const BOUND: usize = 64 * 1024;

fn model(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/../model-weights/autoscaler-{name}.asq",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// Names the kernels of this architecture the CPU lacks: their entries are not run.
fn note_skipped() {
    let kernels: &[&str] = if cfg!(target_arch = "x86_64") {
        &["vnni512", "avxvnni", "avx2", "block8", "pairs"]
    } else if cfg!(target_arch = "aarch64") {
        &["sdot", "neon", "block8", "pairs"]
    } else {
        &["block8", "pairs"]
    };
    for k in kernels {
        if autoscaler::conv::ConvKernel::by_name(k).is_none() {
            eprintln!("stack_bound: this CPU lacks the {k} kernel; its entries are skipped");
        }
    }
}

fn check(model_name: &str) {
    note_skipped();
    let blob = model(model_name);
    for entry in stack_entries::names() {
        if entry == "baseline" {
            continue;
        }
        let expected = stack_entries::run_on_stack(&entry, &blob, 16 << 20)
            .unwrap_or_else(|e| panic!("{entry} on {model_name}: {e}"));
        let got = stack_entries::run_on_stack(&entry, &blob, BOUND)
            .unwrap_or_else(|e| panic!("{entry} on {model_name} ({} KiB): {e}", BOUND / 1024));
        assert_eq!(
            got, expected,
            "{entry} on {model_name}: other bytes on a small stack"
        );
    }
}

/// The MCU model (the firmware's: strided, 32 channels).
#[test]
#[cfg_attr(
    miri,
    ignore = "spawns threads with small stacks; miri runs the engine's own tests"
)]
fn every_entry_point_runs_on_64_kib_mcu() {
    check("mcu-c32");
}

/// The mid model: 64-channel 3×3 layers, the largest forms the vector kernels pack.
#[test]
#[cfg_attr(
    miri,
    ignore = "spawns threads with small stacks; miri runs the engine's own tests"
)]
fn every_entry_point_runs_on_64_kib_mid() {
    check("mid-c64");
}

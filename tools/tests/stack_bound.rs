//! Issue 41 item 4, "Bounded stack": every public entry point of the engine (parse, scratch
//! sizing, planning, preparation, every extraction entry point and schedule, the conv kernels
//! this CPU runs, prepared and unprepared) and the tools' library entry points (extraction,
//! local and whole-image matching, flow) runs on a thread of 64 KiB of stack, with the same
//! result as on the main thread's. docs/RELIABILITY.md ("Bounded stack") has the measured
//! figures (`tools/scripts/stack.sh`).
//!
//! The bound is for optimised builds (`cargo test --release`), as the engine ships; an
//! unoptimised build keeps every temporary in its own stack slot, so the debug run of this test
//! checks a looser bound (see [`LIMIT`]). A stack overflow aborts the test process: that is the
//! failure.

mod stack_entries;

/// The bound of issue 41 item 4.
const BOUND: usize = 64 * 1024;

/// The one exception on the host: [`autoscaler::conv::ConvKernel::Pairs`], the Cortex-M kernel
/// (never the one `ConvKernel::detect` picks on x86-64 or AArch64), keeps 31 KiB of working
/// arrays for the whole run; with the plan in the entry's frame (`extract`, `extract_into`,
/// `extract_prepared`: 6.5 KiB on x86-64) it needs up to 70 KiB.
const PAIRS_BOUND: usize = 72 * 1024;

/// The stack each entry gets: [`BOUND`] (or [`PAIRS_BOUND`]) in optimised builds, 4 × that
/// in debug builds.
fn limit(entry: &str) -> usize {
    let bound = if entry.ends_with("/pairs") && !entry.starts_with("conv") {
        PAIRS_BOUND
    } else {
        BOUND
    };
    if cfg!(debug_assertions) {
        4 * bound
    } else {
        bound
    }
}

const LIMIT: &str = "64 KiB optimised, 256 KiB debug";

fn model(name: &str) -> Vec<u8> {
    let path = format!(
        "{}/../model-weights/autoscaler-{name}.asq",
        env!("CARGO_MANIFEST_DIR")
    );
    std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn check(model_name: &str) {
    let blob = model(model_name);
    for entry in stack_entries::names() {
        if entry == "baseline" {
            continue;
        }
        let expected = stack_entries::run_on_stack(&entry, &blob, 16 << 20)
            .unwrap_or_else(|e| panic!("{entry} on {model_name}: {e}"));
        let got = stack_entries::run_on_stack(&entry, &blob, limit(&entry))
            .unwrap_or_else(|e| panic!("{entry} on {model_name} ({LIMIT}): {e}"));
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

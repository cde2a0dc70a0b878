//! Target facts that stable `cfg(target_feature)` does not expose.
//!
//! `autoscaler_smlad`: the target is Armv7E-M (`thumbv7em-*`: Cortex-M4, M7), whose DSP
//! extension, and with it SMLAD, is part of the architecture. Stable Rust hides the `dsp`
//! target feature from `cfg`, so the Cortex-M conv kernel learns it from the target name.
//!
//! `autoscaler_mclass`: the target is an M-profile Arm core (`thumbv6m-`, `thumbv7m-`,
//! `thumbv7em-`, `thumbv8m.*`), whose LLVM backend unrolls small loops at run time; see
//! `keep_rolled` in `src/arch.rs`.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(autoscaler_smlad)");
    println!("cargo::rustc-check-cfg=cfg(autoscaler_mclass)");
    println!("cargo::rerun-if-changed=build.rs");
    let target = std::env::var("TARGET").unwrap_or_default();
    if target.starts_with("thumbv7em-") {
        println!("cargo::rustc-cfg=autoscaler_smlad");
    }
    if ["thumbv6m-", "thumbv7m-", "thumbv7em-", "thumbv8m"]
        .iter()
        .any(|p| target.starts_with(p))
    {
        println!("cargo::rustc-cfg=autoscaler_mclass");
    }
}

//! Runs one public entry point on a thread with a given stack, for `tools/scripts/stack.sh`,
//! which bisects the smallest stack each one runs on (a stack overflow aborts this process;
//! that is the signal). Issue 41 item 4, docs/RELIABILITY.md "Bounded stack".
//!
//! ```sh
//! cargo run --release -p autoscaler-tools --example stack_probe -- list
//! cargo run --release -p autoscaler-tools --example stack_probe -- ENTRY MODEL.asq STACK_BYTES
//! cargo run --release -p autoscaler-tools --example stack_probe -- packing MODEL.asq
//! ```
//!
//! Prints a checksum of the entry's output on success (the same on every stack size);
//! `packing` prints each kernel's `packing_len` for the model (the scratch an unprepared run
//! adds).

#[path = "../tests/stack_entries/mod.rs"]
mod stack_entries;

use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.as_slice() {
        [list] if list == "list" => {
            for name in stack_entries::names() {
                println!("{name}");
            }
            ExitCode::SUCCESS
        }
        [packing, model] if packing == "packing" => {
            let blob = std::fs::read(model).expect("model blob");
            let model = autoscaler::Model::parse(&blob).expect("model parses");
            for kernel in autoscaler::conv::ConvKernel::available() {
                let bytes = autoscaler::packing_len(&model, kernel);
                println!("{} {bytes}", kernel.name());
            }
            ExitCode::SUCCESS
        }
        [entry, model, stack] => {
            let blob = std::fs::read(model).expect("model blob");
            let stack: usize = stack.parse().expect("stack bytes");
            match stack_entries::run_on_stack(entry, &blob, stack) {
                Ok(sum) => {
                    println!("{sum:016x}");
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("{entry}: {e}");
                    ExitCode::from(2)
                }
            }
        }
        _ => {
            eprintln!(
                "usage: stack_probe list | stack_probe ENTRY MODEL.asq STACK_BYTES | stack_probe packing MODEL.asq"
            );
            ExitCode::from(2)
        }
    }
}

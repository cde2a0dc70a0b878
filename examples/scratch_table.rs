//! Prints the scratch / halo-recomputation tables of README.md and the crate docs for a model:
//! for each image size and tile size, `scratch_len` in bytes and, in brackets, the MACs a tiled
//! run executes relative to an untiled one (`Plan::macs`); then the same for the streamed
//! schedule (`ExtractConfig::streamed`) with full-width bands and bands of 64 and 128 columns.
//!
//! ```text
//! cargo run --release --example scratch_table -- [MODEL.asq]   (default: the shipped x4-c32)
//! ```
//!
//! Regenerating the table in the docs is this command; no test writes it.

use std::process::ExitCode;

use autoscaler::{ExtractConfig, Model, Plan};

const IMAGES: [(usize, usize); 4] = [(64, 48), (160, 120), (320, 240), (640, 480)];
const TILES: [usize; 4] = [8, 16, 32, 64];

/// `1234567` as `1 234 567`, the docs' thousands separator.
fn grouped(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, ch) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(' ');
        }
        out.push(ch);
    }
    out
}

fn run() -> Result<(), String> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "model-weights/autoscaler-x4-c32.asq".into());
    let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
    let model = Model::parse(&bytes).map_err(|e| format!("{path}: {e}"))?;
    let header: Vec<String> = TILES.iter().map(|t| format!("{t}×{t}")).collect();
    println!(
        "| image \\ tile | {} | untiled |",
        header.join(" | ").replace("32×32", "32×32 (default)")
    );
    println!("|---{}|---|", "|---".repeat(TILES.len()));
    for (w, h) in IMAGES {
        let mut cells = Vec::new();
        for t in TILES.iter().copied().map(|t| ExtractConfig::new(t, t)) {
            let plan = Plan::new(&model, w, h, &t).map_err(|e| e.to_string())?;
            let overhead = plan.macs().overhead();
            cells.push(format!("{} (×{overhead:.2})", grouped(plan.scratch_len())));
        }
        let untiled =
            Plan::new(&model, w, h, &ExtractConfig::untiled()).map_err(|e| e.to_string())?;
        let label = format!("{w}×{h}");
        println!(
            "| {label:<7} | {} | {} |",
            cells.join(" | "),
            grouped(untiled.scratch_len())
        );
    }
    println!();
    println!("Streamed (`ExtractConfig::streamed(band, strip)`):");
    println!();
    println!("| image \\ band × strip | full × 1 | full × 4 | full × 8 | 128 × 4 | 64 × 4 |");
    println!("|---|---|---|---|---|---|");
    for (w, h) in IMAGES {
        let mut cells = Vec::new();
        for (band, strip) in [(w, 1), (w, 4), (w, 8), (128, 4), (64, 4)] {
            let plan = Plan::new(&model, w, h, &ExtractConfig::streamed(band, strip))
                .map_err(|e| e.to_string())?;
            let overhead = plan.macs().overhead();
            cells.push(format!("{} (×{overhead:.2})", grouped(plan.scratch_len())));
        }
        let label = format!("{w}×{h}");
        println!("| {label:<7} | {} |", cells.join(" | "));
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("scratch_table: {message}");
            ExitCode::FAILURE
        }
    }
}

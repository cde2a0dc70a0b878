//! Prints the scratch / halo-recomputation tables of README.md and the crate docs for a model:
//! for each image size and tile size, `scratch_len` in bytes and, in brackets, the MACs a tiled
//! run executes relative to an untiled one (`Plan::macs`); then the same for the streamed
//! schedule (`ExtractConfig::streamed`) with full-width bands and bands of 64 and 128 columns.
//!
//! ```text
//! cargo run --release --example scratch_table -- [MODEL.asq]   (default: the shipped x4-c32)
//! cargo run --release --example scratch_table -- MODEL.asq --rings WxH
//! ```
//!
//! `--rings WxH` prints instead where the streamed scratch (full width × 1) goes at that size:
//! the rows and bytes of every ring buffer (each scale's level and every op), per scale, and
//! the regions outside the rings (`Plan::level_ring`, `Plan::op_ring`, `Plan::scratch_layout`).
//!
//! Regenerating the table in the docs is this command; no test writes it.

use std::process::ExitCode;

use autoscaler::graph::{Input, Net, OpKind};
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

/// What op `i` computes, in a few words.
fn describe(model: &Model<'_>, i: usize) -> String {
    let op = &model.graph().ops()[i];
    let net = match op.net {
        Net::Feature => "feature",
        Net::Attention => "attention",
    };
    let from = match op.input {
        Input::Level => "level".to_string(),
        Input::Op(j) => format!("op {j}"),
    };
    let what = match op.kind {
        OpKind::Conv {
            kernel,
            stride,
            depthwise,
            residual,
            ..
        } => {
            let mut d = format!("{kernel}×{kernel}");
            if depthwise {
                d.push_str(" depthwise");
            }
            d.push_str(" conv");
            if stride > 1 {
                d.push_str(&format!(" /{stride}"));
            }
            if let Some(r) = residual {
                d.push_str(&format!(" + op {r}"));
            }
            d
        }
        OpKind::Relu => "ReLU".into(),
        OpKind::Upsample { to } => format!("upsample to op {to}"),
        OpKind::Concat { second, .. } => format!("concat with op {second}"),
        OpKind::Add { second, .. } => format!("add op {second}"),
    };
    format!("{net}: {what} of {from}")
}

/// The ring table of `--rings`.
fn rings(model: &Model<'_>, width: usize, height: usize) -> Result<(), String> {
    let plan = Plan::new(model, width, height, &ExtractConfig::streamed(width, 1))
        .map_err(|e| e.to_string())?;
    let scales = model.scales().len();
    let layout = plan.scratch_layout();
    println!(
        "Streamed scratch at {width}×{height} (full width × 1): {} bytes; ring rows / bytes per scale",
        grouped(plan.scratch_len())
    );
    println!();
    let header: Vec<String> = (0..scales).map(|k| format!("scale {k}")).collect();
    println!("| ring | channels | {} |", header.join(" | "));
    println!("|---|---:|{}", "---:|".repeat(scales));
    let cell = |r: Option<autoscaler::RingSize>| match r {
        Some(r) if r.bytes > 0 => format!("{} / {}", r.rows, grouped(r.bytes)),
        _ => "–".to_string(),
    };
    let level: Vec<String> = (0..scales).map(|k| cell(plan.level_ring(k))).collect();
    println!(
        "| level | {} | {} |",
        model.input().channels(),
        level.join(" | ")
    );
    for (i, op) in model.graph().ops().iter().enumerate() {
        let cells: Vec<String> = (0..scales).map(|k| cell(plan.op_ring(k, i))).collect();
        println!(
            "| op {i}: {} | {} | {} |",
            describe(model, i),
            op.channels,
            cells.join(" | ")
        );
    }
    let totals: Vec<String> = (0..scales).map(|k| grouped(layout.streams[k])).collect();
    println!("| **all rings** | | {} |", totals.join(" | "));
    let features: Vec<String> = (0..scales).map(|k| grouped(layout.features[k])).collect();
    println!(
        "| kept features (fusion; streamed, none: it reads F in its ring) | | {} |",
        features.join(" | ")
    );
    println!(
        "| attention weights, descriptors | | {} + {} |{}",
        grouped(layout.attention),
        grouped(layout.descriptors),
        " |".repeat(scales.saturating_sub(1))
    );
    Ok(())
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .cloned()
        .unwrap_or_else(|| "model-weights/autoscaler-x4-c32.asq".into());
    let bytes = std::fs::read(&path).map_err(|e| format!("{path}: {e}"))?;
    let model = Model::parse(&bytes).map_err(|e| format!("{path}: {e}"))?;
    if let Some(at) = args.iter().position(|a| a == "--rings") {
        let size = args.get(at + 1).ok_or("--rings needs WxH")?;
        let (w, h) = size
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .filter(|&(w, h): &(usize, usize)| w > 0 && h > 0)
            .ok_or_else(|| format!("--rings: {size:?} is not WxH"))?;
        return rings(&model, w, h);
    }
    let header: Vec<String> = TILES.iter().map(|t| format!("{t}×{t}")).collect();
    println!("| image \\ tile | {} | untiled |", header.join(" | "));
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

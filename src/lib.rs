//! AutoScaler int8 engine for microcontrollers: `#![no_std]`, no heap, no `unsafe` outside the
//! places listed under the anti-goals below (the vector conv kernels chosen at run time, their
//! x86-64 detection and word views, and the Armv7E-M `asm!` loops).
//!
//! AutoScaler (Wang et al., CVPR 2017) computes a dense descriptor map — C int8 values per pixel
//! whose inner products are highest between corresponding pixels of two images — from a feature
//! net run on an image pyramid, fused by a per-pixel softmax attention over the scales. This
//! crate runs the quantized model integer-only, exactly as `docs/NUMERICS.md` specifies, from a
//! blob in the format of `docs/FORMAT.md` §2 (written by `convert-weights`).
//!
//! # Design
//! - **No heap, no copies.** The model is parsed zero-copy from `&[u8]` (e.g. `include_bytes!` in
//!   flash); the image is borrowed ([`ImageView`]); all working memory is one caller-provided
//!   scratch slice whose exact size [`scratch_len`] tells in advance.
//! - **Streaming output.** Descriptors are delivered tile by tile to a [`DescriptorSink`], so
//!   firmware never holds an H×W×C buffer; [`extract_into`] fills a full buffer on top.
//! - **Bounded scratch.** With tiles ([`ExtractConfig::new`]) scratch grows with the tile size
//!   and the model, not with the image (NUMERICS.md §9); halos are recomputed, and
//!   [`Plan::macs`] reports what that costs. The default ([`ExtractConfig::default`]) streams
//!   full-width bands a row at a time instead ([`Schedule::Rows`]): every value computed once,
//!   in scratch that grows with the image width only.
//! - **Bit-exact.** Integer arithmetic only: every tile size, image size and target gives the
//!   same bytes.
//!
//! # Anti-goals
//! - No float inference (the f32 reference lives in `autoscaler-tools`), no training, no
//!   matching (inner products over descriptors are the caller's, NUMERICS.md §10).
//! - No threads, no allocation, no global state; `#![deny(unsafe_code)]`, allowed only here:
//!   - the vector kernels `src/conv/vnni.rs` (AVX-512 VNNI), `src/conv/avx2.rs` (AVX2,
//!     AVX-VNNI) and `src/conv/neon.rs` (AArch64 NEON and `sdot`), with their submodules:
//!     calls of `#[target_feature]` functions made reachable only by a detected token
//!     ([`conv::ConvKernel::detect`]) and vector loads/stores;
//!   - their one microkernel, `src/conv/mac.rs` (unchecked strip and weight loads), the
//!     x86-64 feature detection, `src/arch/x86.rs` (cpuid and XCR0), and the one view of
//!     prepared `i64` words as narrower integers, `src/conv/words.rs`;
//!   - on Armv7E-M (Cortex-M4/M7, `cfg(autoscaler_smlad)`), the DSP inner loops written as
//!     `asm!` next to the portable loop they replace: the SMLAD dot products of
//!     `src/conv/pairs.rs` and its im2col widening (`conv/pairs/columns.rs`), the blocked
//!     output stage (`conv/output.rs`), the depthwise loops (`conv/depthwise.rs`), the ReLU
//!     of `src/conv.rs` (SSUB8/SEL), the descriptor norm's sum of squares and division
//!     (`numerics/descriptor_norm.rs`), the row and column blends of up-sampling (`numerics/resample.rs`,
//!     `ops.rs`), fusion's per-value loops and requantization (`fuse.rs`), and the row copy
//!     and the empty `keep_rolled` of `src/arch.rs`.
//!
//!   Each use states its invariant (`SAFETY:`); every vector kernel is tested bit-identical
//!   to the portable one, and each asm loop runs over ranges checked before it (a block's
//!   output stage once for the block), compared with the host by the firmware's digests
//!   (`tests/firmware/run.sh`).
//! - No image decoding or colour conversion beyond [`numerics::luma`]: a gray model takes a
//!   [`PixelFormat::Gray8`] view, an RGB model an [`PixelFormat::Rgb8`] view.
//!
//! # Example
//! ```no_run
//! use autoscaler::{extract, scratch_len, DescriptorTile, ExtractConfig, ImageView, Model, PixelFormat};
//!
//! # fn run(blob: &[u8], pixels: &[u8], scratch: &mut [i8]) -> Result<(), autoscaler::Error> {
//! let model = Model::parse(blob)?;                       // validates everything up front
//! let image = ImageView::packed(pixels, 64, 48, PixelFormat::Rgb8)?;
//! let config = ExtractConfig::new(16, 16);
//! let needed = scratch_len(&model, 64, 48, &config)?;    // exact bytes, e.g. for a static buffer
//! assert!(scratch.len() >= needed);
//! let mut checksum = 0u32;
//! extract(&model, &image, &config, scratch, &mut |tile: &DescriptorTile<'_>| {
//!     for &d in tile.descriptors {
//!         checksum = checksum.wrapping_mul(31).wrapping_add(d as u8 as u32);
//!     }
//!     Ok::<(), core::convert::Infallible>(())
//! })
//! .map_err(|e| match e {
//!     autoscaler::ExtractError::Engine(e) => e,
//!     autoscaler::ExtractError::Sink(never) => match never {},
//! })?;
//! # Ok(()) }
//! ```
//!
//! # Scratch contract
//! [`extract()`] takes `&mut [i8]` scratch (activations are int8; the i8 element type lets tiles
//! hand out `&[i8]` descriptors without `unsafe`). It returns [`Error::ScratchTooSmall`] before
//! computing anything when the slice is shorter than [`scratch_len`]; bytes past that length are
//! not touched. Parsing, planning and extraction never panic on any input (blob, image, sizes,
//! scratch); the only documented panics are [`digest`]'s checks of caller bugs.
//!
//! # Scratch and halo cost
//! Scratch bytes ([`Plan::scratch_len`]; an unprepared run adds [`packing_len`]) and MACs
//! relative to an untiled run ([`Macs::overhead`];
//! `cargo run --release --example scratch_table` prints the table) for the shipped model's
//! shape (x4: factors ½, 1, 3⁄2, 2; C = 32; 5 + 4 blocks; RGB):
//!
//! | image \ tile | 8×8 | 16×16 | 32×32 | 64×64 | untiled |
//! |---|---|---|---|---|---|
//! | 64×48   | 135 694 (×4.71) | 234 284 (×2.17) | 592 171 (×1.40) | 1 506 304 (×1.00) | 1 506 304 |
//! | 160×120 | 140 268 (×5.52) | 234 284 (×2.63) | 695 244 (×1.58) | 2 271 830 (×1.21) | 9 413 120 |
//! | 320×240 | 140 268 (×5.80) | 234 284 (×2.72) | 695 244 (×1.68) | 2 368 684 (×1.26) | 37 647 360 |
//! | 640×480 | 140 268 (×5.95) | 234 284 (×2.79) | 695 244 (×1.71) | 2 368 684 (×1.31) | 150 599 680 |
//!
//! Once the image exceeds the tile plus its halo, scratch stops growing. 32×32 tiles were the
//! default until the strided models shipped, where their halos cost most (×7.9 of the MCU
//! model's MACs at 320×240); [`ExtractConfig::default`] is now the streamed schedule, ×1.00
//! for every model ([`Schedule`] says what each costs). The halo is deep: 20
//! 3×3 layers at factor 1 (feature + attention net), 11 at the other factors. Besides scratch,
//! a run uses about 58 KiB of stack on Cortex-M (the kernels' working arrays, 18 KiB of them the
//! filters widened from the blob; at most 59,208 B painted high-water for the shipped models,
//! `tests/firmware/MODELS.md`). On x86-64 no entry point needs a thread stack over 60 KiB
//! (release; 63 KiB with the Cortex-M kernel forced on a host): an unprepared run packs each
//! layer's form for the vector kernels into [`packing_len`] bytes of its scratch, which
//! [`scratch_len`] includes (docs/RELIABILITY.md, "Bounded stack").
//!
//! # Prepare once, extract many
//! [`Prepared::new`] computes the form of each conv layer that one kernel wants into persistent
//! memory the caller provides ([`prepared_len`] words), and [`extract_prepared`] uses it for
//! every tile and call: the same bytes as [`extract()`]. The AVX-512 VNNI kernel packs weights
//! and folds offsets (198 KiB for the shipped x4); the Cortex-M kernel
//! ([`conv::ConvKernel::Pairs`]) keeps only output-stage constants and residual tables (15 KB
//! for the MCU model) and reads the int8 filters from the blob, in flash on a microcontroller;
//! [`conv::ConvKernel::Block8`] reads the blob as it is. Without preparation each kernel
//! derives its form per call. The plan too can be made once: [`Plan::new`] for the image size and
//! configuration, then [`extract_planned`] for every frame (planning walks the schedule's
//! strips to size the rings, about 2 % of a 160×120 frame of the MCU model on the M7).
//!
//! # Modules, in pipeline order
//! [`format`] (blob and parser; format 1 fixes the layout by block counts, format 2 stores an
//! op table) → [`graph`] (the network as an op list, the spine every later stage walks) →
//! [`prepare`] (per-kernel layer forms, once per model) → [`image`] → [`plan`] (tiling,
//! scratch, MACs: the graph walked backwards) → [`pyramid`] →
//! [`conv`] (3×3, 1×1, depthwise, stride 1 or 2) and [`ops`] (upsample, concat, add) →
//! [`attention`] (softmax over the head's logits) → [`fuse`] (and §12's normalisation) →
//! [`mod@extract`] (driver: the graph walked forwards); [`numerics`] holds every integer rule,
//! [`map`] the regions and frames every stage shares (a leaf: it imports nothing else);
//! [`digest`] fingerprints descriptor maps; [`error`].
#![no_std]
#![deny(unsafe_code)]
#![warn(missing_docs)]
// Kernels index several parallel per-scale / per-layer arrays by one index; iterators would hide that.
#![allow(clippy::needless_range_loop)]

mod arch;
pub mod attention;
pub mod conv;
pub mod digest;
pub mod error;
pub mod extract;
pub mod format;
pub mod fuse;
pub mod graph;
pub mod image;
pub mod map;
pub mod numerics;
pub mod ops;
pub mod plan;
pub mod prepare;
pub mod pyramid;
#[cfg(test)]
mod test_rng;

pub use error::{Error, ErrorKind, ExtractError, FormatError, FormatErrorKind, Section};
pub use extract::{
    extract, extract_into, extract_observed, extract_planned, extract_prepared, DescriptorSink,
    DescriptorTile, ExtractObserver, Stage,
};
pub use format::{
    crc32, seal, FusionRecord, Header, InputKind, InputNorm, Layer, LayerKind, LayerRecord, Model,
    NormRounding, Scale, Variant,
};
pub use image::{ImageView, PixelFormat, MAX_DIMENSION};
pub use plan::{scratch_len, ExtractConfig, Macs, Plan, RingSize, Schedule, ScratchLayout};
pub use prepare::{packing_len, prepared_len, Prepared};

impl From<FormatError> for Error {
    fn from(e: FormatError) -> Self {
        Error::Model(e)
    }
}

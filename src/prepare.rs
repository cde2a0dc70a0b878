//! Prepare once, extract many (TFLite Micro's Prepare/Eval split): the form of a model's conv
//! layers that one [`ConvKernel`] wants, computed once into caller-provided persistent memory
//! sized by [`prepared_len`], then used by every [`crate::extract_prepared`] call and every tile.
//!
//! What a kernel prepares:
//! - `ConvKernel::Vnni512` (x86-64): weights packed into 4-input × 16-channel groups for
//!   `vpdpbusd`, the bias folded with the zero-point correction `(z_in + 128)·Σw`, and the
//!   requantization constants in vector-lane order, per conv layer within its budgets. Without
//!   preparation [`crate::extract()`] does this for every layer × scale × tile, into
//!   [`packing_len`] bytes of its scratch (the vector kernels alike).
//! - `ConvKernel::Avx2` (x86-64): weights widened to i16 in input-channel pairs, 3×3 layers
//!   as their Winograd F(2×2, 3×3) transform (16 taps per filter), and the requantization
//!   constants in vector-lane order; `ConvKernel::AvxVnni`: the VNNI weight layout with the
//!   same constants, the zero-point correction folded into the bias.
//! - `ConvKernel::Neon` / `ConvKernel::Sdot` (AArch64): weights by 8 output channels, widened
//!   to i16 (NEON) or in groups of 4 inputs with the `z_in·Σw` correction (`sdot`).
//! - [`ConvKernel::Pairs`] (the Cortex-M kernel): per dense conv layer, a residual layer's
//!   table of the 256 block-input terms (512 B), which was 256 requantizations per conv call,
//!   and every channel's output-stage constants (16 B a channel): 14,928 B for the MCU model.
//!   No filters: the kernel reads the blob's int8 filters where they lie (in flash on a
//!   microcontroller) and widens them with SXTB16 (`conv/pairs.rs`, `pack_pair`) into its
//!   working arrays, once a conv call for a layer of up to 9,216 weights, once a block of
//!   pixels per channel pair for a wider one. Depthwise layers are read from the blob.
//! - [`ConvKernel::Block8`]: nothing (`prepared_len` is 0); it reads weights and per-channel
//!   parameters straight from the blob and widens each filter per 8-pixel block.
//!
//! The alternative — weights laid out packed in the blob by `convert-weights` — was not taken:
//! the packed form is specific to one kernel and one ISA, and a blob is meant to run on every
//! target bit-exactly. For the Cortex-M kernel it was measured (issue 38) as the filters
//! prepared in RAM, which run the same loop as a packed form read from flash would: the
//! widening costs the MCU model 2.5 % more instructions on the M7 and 2.3 % on the M4
//! (`tests/firmware/MODELS.md`), and saves twice the filters' bytes, in RAM (125,744 B for the
//! MCU model) or flash, and half the weight bytes read per frame on a part whose flash has wait
//! states. README.md (Benchmarks) and tests/firmware/RESULTS.md measure what preparing saves
//! and costs.

use crate::conv::{ConvKernel, PreparedLayer};
use crate::error::Error;
use crate::format::{Model, MAX_LAYERS};

/// Persistent memory [`Prepared::new`] needs for `model` and `kernel`, in `i64` words (0 for
/// kernels that prepare nothing).
pub fn prepared_len(model: &Model<'_>, kernel: ConvKernel) -> usize {
    (0..model.layer_count())
        .filter_map(|i| model.layer(i))
        .map(|layer| kernel.prepared_words(&layer))
        .sum()
}

/// Bytes of scratch an unprepared run of `model` with `kernel` ([`crate::extract()`],
/// [`crate::extract_into`]) adds to [`crate::Plan::scratch_len`] to pack each layer's form
/// per call (what [`Prepared`] holds once for all): the largest form the kernel packs per
/// call, in `i64` words, plus 7 bytes to align them in any scratch; 0 for the kernels that
/// pack nothing per call ([`ConvKernel::Pairs`], [`ConvKernel::Block8`]: the firmware's) and
/// for every prepared run. Before issue 41 item 4 this form was a stack buffer of the
/// kernel's largest (139 KiB for AVX2); in scratch, it is only the model's largest layer's.
pub fn packing_len(model: &Model<'_>, kernel: ConvKernel) -> usize {
    let words = (0..model.layer_count())
        .filter_map(|i| model.layer(i))
        .map(|layer| kernel.per_call_words(&layer, 1))
        .max()
        .unwrap_or(0);
    if words == 0 {
        0
    } else {
        words * 8 + 7
    }
}

/// A model prepared for one kernel: the model, the kernel and, per conv layer, its prepared
/// form in the caller's memory.
#[derive(Debug, Clone, Copy)]
pub struct Prepared<'m, 'p> {
    model: &'m Model<'m>,
    kernel: ConvKernel,
    /// Word range of each layer's form in `words` (empty: the layer runs unprepared).
    spans: [(u32, u32); MAX_LAYERS],
    words: &'p [i64],
}

impl<'m, 'p> Prepared<'m, 'p> {
    /// Prepares every conv layer of `model` for `kernel` into the first
    /// [`prepared_len`]`(model, kernel)` words of `memory`; the rest is not touched.
    ///
    /// Stack: under 1 KiB above a thread's own on x86-64, release (docs/RELIABILITY.md,
    /// "Bounded stack").
    ///
    /// # Errors
    /// [`Error::PreparedTooSmall`] when `memory` is shorter than that.
    pub fn new(
        model: &'m Model<'m>,
        kernel: ConvKernel,
        memory: &'p mut [i64],
    ) -> Result<Self, Error> {
        let needed = prepared_len(model, kernel);
        if memory.len() < needed {
            return Err(Error::PreparedTooSmall {
                needed,
                provided: memory.len(),
            });
        }
        let mut spans = [(0u32, 0u32); MAX_LAYERS];
        let mut at = 0usize;
        for (i, span) in spans.iter_mut().enumerate().take(model.layer_count()) {
            let Some(layer) = model.layer(i) else {
                continue;
            };
            let n = kernel.prepared_words(&layer);
            if n == 0 {
                continue;
            }
            if kernel.prepare(&layer, &mut memory[at..at + n]) {
                // needed ≤ memory.len(), and a slice never holds more than isize::MAX bytes.
                *span = (at as u32, (at + n) as u32);
            }
            at += n;
        }
        Ok(Prepared {
            model,
            kernel,
            spans,
            words: &memory[..needed],
        })
    }

    /// The model.
    pub fn model(&self) -> &'m Model<'m> {
        self.model
    }

    /// The kernel it was prepared for.
    pub fn kernel(&self) -> ConvKernel {
        self.kernel
    }

    /// Conv layer `index`'s prepared form ([`PreparedLayer::NONE`] when it has none).
    pub fn layer(&self, index: usize) -> PreparedLayer<'p> {
        match self.spans.get(index) {
            Some(&(a, b)) if b > a => {
                PreparedLayer(self.words.get(a as usize..b as usize).unwrap_or(&[]))
            }
            _ => PreparedLayer::NONE,
        }
    }
}

//! Depthwise 3×3 conv (NUMERICS.md §11), every kernel's: `acc[c] = bias[c] + Σ_t w[c][t]·(x[c] −
//! z_in)` over the taps inside the input map, then §8's requantization, residual and clamp.
//!
//! Why channel-outer: a depthwise output reads 9 inputs of its own channel and nothing else, so
//! the loop walks one channel along one output row at a time. Its 9 weights and its
//! requantization constants stay in registers, each input column is summed into the outputs
//! that read it as it is read, and an output costs 3 loads (stride 1; 6 at stride 2) and 9
//! multiply-accumulates into a block of sums, which the dense kernel's output stage
//! ([`Out::store_strided`]) then requantizes in its own frame, with each case's test done once.
//!
//! Measured on Cortex-M with `tests/firmware/profile.py` (MCU model, 64×48): the previous loop
//! (taps outermost, one i32 accumulator per channel in memory) spent a load, a store and a
//! widening per multiply-accumulate; reading the rows through `step_by` iterators and
//! requantizing inside the tap loop cost about 100 instructions an output, a window of the last
//! three input columns about 58, pending column sums (`Taps::sums`) fewer. Nine weights, the
//! window and three row pointers did not fit the 13 registers; one pass per tap row (three
//! weights each) fits them but spent more on the sums' loads and stores and the passes' set-up
//! (69).
//!
//! On Armv7E-M the outputs of a row whose columns lie inside the map run in an `asm!` loop
//! (`stride1_inside`, `stride2_inside`): the compiled loop kept the weights and row pointers on
//! the stack; the asm keeps the rows and pending sums in registers, packs each column's top
//! two taps for one SMLAD, and reads the packed weights from one small array (21 and 27
//! instructions an output at stride 1 and 2, about 40 and 56 compiled).
//!
//! Borders: a tap row outside the map gets zero weights and reads the centre row (always inside:
//! the output map is `⌈input / stride⌉`), a tap column outside it reads the value `z_in`, so
//! both contribute exactly 0, as §11's "taps inside the map" requires.

use super::output::{Channel, Out, ResidualTable, Strided};
use super::{ConvDims, Frame, Params};

use crate::error::Error;
use crate::format::Layer;
use crate::map::Rect;

// The vector kernels' loop: one pixel's channels in vector groups.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
mod lanes;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) use lanes::ByLanes;

/// Most channels a depthwise layer may have: the blob's channel bound.
const MAX: usize = crate::format::MAX_CHANNELS as usize;

/// Outputs per block of sums: 256 bytes of stack.
const BLOCK: usize = 64;

/// The depthwise conv of `layer` over `region` of the output map; the caller has checked the
/// shapes ([`super::check_shapes`]), this checks the slices it cuts.
pub(super) fn depthwise(
    layer: &Layer<'_>,
    dims: &ConvDims,
    input: &[i8],
    in_frame: &Frame,
    output: &mut [i8],
    out_frame: &Frame,
    region: &Rect,
) -> Result<(), Error> {
    let rec = &layer.record;
    let c = usize::from(rec.out_channels);
    if c > MAX || usize::from(rec.in_channels) != c || region.area() == 0 {
        return if c > MAX || usize::from(rec.in_channels) != c {
            Err(Error::KernelShape)
        } else {
            Ok(())
        };
    }
    let weights = layer.weight_bytes();
    let params = Params::of(layer);
    let out = Out::of(layer);
    let residual_words = out.residual_words();
    let residuals = residual_words.as_ref().map(ResidualTable);
    let mut sums = [0i32; BLOCK];
    let z_in = i32::from(rec.input_zero);
    let stride = dims.stride;
    let (x0, x1) = (region.x.start, region.x.end);
    let n_out = x1 - x0;
    // Input columns the row reads: `stride·x − 1 ..= stride·(x1 − 1) + 1`, clipped to the map.
    let first = (stride * x0).checked_sub(1);
    let lo = first.unwrap_or(0);
    let hi = (stride * (x1 - 1) + 2).min(dims.in_w);
    for y in region.y.start..region.y.end {
        let centre = stride * y;
        let mut rows: [&[i8]; 3] = [&[]; 3];
        let mut inside = [false; 3];
        for ky in 0..3 {
            let iy = (centre + ky).checked_sub(1).filter(|&iy| iy < dims.in_h);
            inside[ky] = iy.is_some();
            let iy = iy.unwrap_or(centre);
            let at = in_frame.index(lo, iy);
            rows[ky] = input
                .get(at..at + (hi - lo) * c)
                .ok_or(Error::KernelShape)?;
        }
        let at = out_frame.index(x0, y);
        let out_row = output
            .get_mut(at..at + n_out * c)
            .ok_or(Error::KernelShape)?;
        // A tap row outside the map weighs 0: each weight times its row's 0 or 1.
        let keep = inside.map(i32::from);
        for o in 0..c {
            // Weights are `[c][ky][kx]`: tap `t` of channel `o` is byte `9·o + t`. (One slice
            // of 9 and the nine products written out: built by `array::from_fn` with a test
            // per tap, they cost about 100 instructions per channel and row on Cortex-M.)
            let wb: &[u8; 9] = weights
                .get(9 * o..9 * o + 9)
                .and_then(|b| b.try_into().ok())
                .ok_or(Error::KernelShape)?;
            let tap = |t: usize| i32::from(wb[t] as i8) * keep[t / 3];
            let w = [
                tap(0),
                tap(1),
                tap(2),
                tap(3),
                tap(4),
                tap(5),
                tap(6),
                tap(7),
                tap(8),
            ];
            let ch = Channel::new(params.bias(o), params.multiplier(o), params.shift(o));
            let mut taps = Taps {
                rows: &rows,
                c,
                z_in,
                at: o,
                pending: [0; 2],
            };
            taps.start(&w, stride, first.is_none());
            let mut done = 0;
            while done < n_out {
                let n = (n_out - done).min(BLOCK);
                let block = &mut sums[..n];
                match stride {
                    1 => taps.sums::<1>(&w, block),
                    _ => taps.sums::<2>(&w, block),
                }
                let dst = out_row.get_mut(done * c + o..).unwrap_or(&mut []);
                out.store_strided(&ch, residuals.as_ref(), Strided::new(block, dst, c));
                done += n;
            }
        }
    }
    Ok(())
}

/// One channel of one output row's three input rows, where its walk stands and its pending sums.
struct Taps<'r, 'i> {
    rows: &'r [&'i [i8]; 3],
    c: usize,
    z_in: i32,
    /// Offset of the next input column's byte of this channel in each row.
    at: usize,
    /// The sums so far of the next outputs: at stride 1 the next one's left and middle
    /// columns and the one after's left column; at stride 2 the next one's left column.
    pending: [i32; 2],
}

impl Taps<'_, '_> {
    /// The next input column, one value per tap row; past the map's right edge a tap reads
    /// `x = z_in`.
    ///
    /// Why one shared offset, not `step_by` iterators over the rows: each `step_by(c).next()`
    /// cost about 20 instructions on Cortex-M. The rows are cut to one length, so a column is
    /// one compare and three loads.
    #[inline(always)]
    fn next(&mut self) -> [i32; 3] {
        let at = self.at;
        self.at += self.c;
        let [r0, r1, r2] = *self.rows;
        let n = r0.len().min(r1.len()).min(r2.len());
        match (r0.get(..n), r1.get(..n), r2.get(..n)) {
            (Some(r0), Some(r1), Some(r2)) if at < n => {
                [i32::from(r0[at]), i32::from(r1[at]), i32::from(r2[at])]
            }
            _ => [self.z_in; 3],
        }
    }

    /// Reads the first output's left column (outside the map, `z_in`, when `left_pad`) and at
    /// stride 1 its middle column, into the pending sums.
    fn start(&mut self, w: &[i32; 9], stride: usize, left_pad: bool) {
        let left = if left_pad {
            [self.z_in; 3]
        } else {
            self.next()
        };
        if stride == 1 {
            let mid = self.next();
            self.pending = [column(w, 0, left) + column(w, 1, mid), column(w, 0, mid)];
        } else {
            self.pending = [column(w, 0, left), 0];
        }
    }

    /// The sums `Σ_t w[t]·(x_t − z_in)` of the next `sums.len()` outputs at stride `S`, in
    /// their own frame.
    ///
    /// Why pending column sums, not a window of inputs: an input column's three taps enter
    /// up to three outputs, as kernel columns 2, 1 and 0; summing each column into the outputs
    /// as it is read leaves two partial sums live instead of six inputs, so the nine weights
    /// fit the registers with them.
    #[inline(never)]
    fn sums<const S: usize>(&mut self, w: &[i32; 9], sums: &mut [i32]) {
        // Σ w·(x − z) as Σ w·x − z·Σw: the offset leaves the per-output loop. Taps outside the
        // map read x = z (so contribute w·z − w·z = 0) and rows outside have zero weights.
        // Every partial sum is exact in i32 (nine products of int8 values).
        let correction = self.z_in.wrapping_mul(w.iter().sum::<i32>()).wrapping_neg();
        // The rows as locals of one length (one bounds test a column), and the outputs whose
        // columns all lie inside the map apart: no `z_in` case in their loop.
        let [r0, r1, r2] = *self.rows;
        let n = r0.len().min(r1.len()).min(r2.len());
        let (r0, r1, r2) = (&r0[..n], &r1[..n], &r2[..n]);
        let (c, mut at) = (self.c.max(1), self.at);
        let columns = n.saturating_sub(at).div_ceil(c);
        let inside = match S {
            1 => columns,
            _ => columns / 2,
        }
        .min(sums.len());
        let (head, tail) = sums.split_at_mut(inside);
        let z = self.z_in;
        let read = |at: usize| match (r0.get(at), r1.get(at), r2.get(at)) {
            (Some(&x0), Some(&x1), Some(&x2)) => [i32::from(x0), i32::from(x1), i32::from(x2)],
            _ => [z; 3],
        };
        let [mut a, mut b] = self.pending;
        #[cfg(autoscaler_smlad)]
        let head = {
            let inside_asm = match S {
                1 => stride1_inside,
                _ => stride2_inside,
            };
            let done = head.len();
            match inside_asm([r0, r1, r2], at, c, w, correction, [a, b], &mut *head) {
                Some(after) => {
                    [a, b] = after;
                    at += S * done * c;
                    &mut head[done..]
                }
                None => head,
            }
        };
        for s in head.iter_mut() {
            crate::arch::keep_rolled();
            *s = output::<S>(w, correction, &mut a, &mut b, || {
                let x = read(at);
                at += c;
                x
            });
        }
        self.at = at;
        for s in tail.iter_mut() {
            *s = output::<S>(w, correction, &mut a, &mut b, || self.next());
        }
        self.pending = [a, b];
    }
}

/// The next output's sum at stride `S` from the pending sums ([`Taps::pending`]), which it
/// advances, reading its new input columns (one at stride 1, two at stride 2) with `next`.
#[inline(always)]
fn output<const S: usize>(
    w: &[i32; 9],
    correction: i32,
    a: &mut i32,
    b: &mut i32,
    mut next: impl FnMut() -> [i32; 3],
) -> i32 {
    if S == 1 {
        let right = next();
        let sum = correction + *a + column(w, 2, right);
        *a = *b + column(w, 1, right);
        *b = column(w, 0, right);
        sum
    } else {
        let mid = next();
        let right = next();
        let sum = correction + *a + column(w, 1, mid) + column(w, 2, right);
        *a = column(w, 0, right);
        sum
    }
}

/// The asm loops' next input column as template lines: its taps at `{at}` of the three rows
/// (LDRSB), the top two packed into `{x0}` (PKHBT), the bottom one in `{x2}`; `{at}` advances
/// by `{c}`.
#[cfg(autoscaler_smlad)]
macro_rules! next_column {
    () => {
        concat!(
            "ldrsb {x0}, [{r0}, {at}]\n",
            "ldrsb {x1}, [{r1}, {at}]\n",
            "ldrsb {x2}, [{r2}, {at}]\n",
            "add {at}, {at}, {c}\n",
            "pkhbt {x0}, {x0}, {x1}, lsl #16",
        )
    };
}

/// [`Taps::sums`] at stride 1 for outputs whose input columns lie inside the map, on
/// Armv7E-M: one asm loop of 21 instructions an output, where the compiled loop reloaded the
/// weights and row pointers from the stack (about 40). Each input column's top two taps are
/// packed into one word (PKHBT) and meet a kernel column's top two weights in one SMLAD; the
/// bottom taps take SMLABB/SMLABT/MLA. The same integers: every product and sum is exact
/// (int8 values, at most nine products). Returns the pending sums after the last output.
///
/// Outputs `k < sums.len()` read column `at + k·c` of each row; `None` (nothing written) unless
/// the last lies inside all three rows.
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn stride1_inside(
    rows: [&[i8]; 3],
    at: usize,
    c: usize,
    w: &[i32; 9],
    correction: i32,
    pending: [i32; 2],
    sums: &mut [i32],
) -> Option<[i32; 2]> {
    let n = sums.len();
    let packed = asm_weights(&rows, at, c, n, w, correction)?;
    let [mut a, mut b] = pending;
    // SAFETY: reads `rows[r][at + k·c]` for `k < n`, the last at `last`, inside every row
    // (checked above); writes the `n` words of `sums`; reads the six words of `packed`. The
    // pointers, offset and count are the asm's own registers; no stack; flags clobbered (SUBS).
    unsafe {
        crate::arch::counted_loop!(
            [
                next_column!(),
                // The output: a + kernel column 2 + the correction.
                "ldr {x1}, [{w}, #8]",
                "smlad {x1}, {x0}, {x1}, {a}",
                "ldr {a}, [{w}, #16]",
                "mla {x1}, {x2}, {a}, {x1}",
                "ldr {a}, [{w}, #20]",
                "add {x1}, {x1}, {a}",
                "str {x1}, [{sums}], #4",
                // a' = b + kernel column 1.
                "ldr {x1}, [{w}, #4]",
                "smlad {a}, {x0}, {x1}, {b}",
                "ldr {x1}, [{w}, #12]",
                "smlabt {a}, {x2}, {x1}, {a}",
                // b' = kernel column 0.
                "ldr {b}, [{w}]",
                "smuad {b}, {x0}, {b}",
                "smlabb {b}, {x2}, {x1}, {b}",
            ],
            read [r0 = rows[0].as_ptr(), r1 = rows[1].as_ptr(), r2 = rows[2].as_ptr()],
            advance [at = at],
            read [c = c, w = packed.as_ptr()],
            keep [a = a, b = b],
            advance [sums = sums.as_mut_ptr()],
            count n,
            scratch [x0, x1, x2],
            options(nostack),
        );
    }
    Some([a, b])
}

/// [`stride1_inside`] at stride 2: output `k` reads columns `at + 2k·c` (middle) and
/// `at + (2k + 1)·c` (right), 27 instructions an output (about 56 compiled). Only the first
/// pending sum is live at stride 2; returns both after the last output, `None` (nothing
/// written) unless the last column lies inside all three rows.
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn stride2_inside(
    rows: [&[i8]; 3],
    at: usize,
    c: usize,
    w: &[i32; 9],
    correction: i32,
    [pending, b]: [i32; 2],
    sums: &mut [i32],
) -> Option<[i32; 2]> {
    let n = sums.len();
    let packed = asm_weights(&rows, at, c, 2 * n, w, correction)?;
    let mut a = pending;
    // SAFETY: reads `rows[r][at + j·c]` for `j < 2n`, the last at `last`, inside every row
    // (checked above); writes the `n` words of `sums`; reads the six words of `packed`. The
    // pointers, offset and count are the asm's own registers; no stack; flags clobbered (SUBS).
    unsafe {
        crate::arch::counted_loop!(
            [
                // The middle column: a + kernel column 1.
                next_column!(),
                "ldr {x1}, [{w}, #4]",
                "smlad {out}, {x0}, {x1}, {a}",
                "ldr {x1}, [{w}, #12]",
                "smlabt {out}, {x2}, {x1}, {out}",
                // The right column: kernel column 2, the correction, the store.
                next_column!(),
                "ldr {x1}, [{w}, #8]",
                "smlad {out}, {x0}, {x1}, {out}",
                "ldr {x1}, [{w}, #16]",
                "mla {out}, {x2}, {x1}, {out}",
                "ldr {x1}, [{w}, #20]",
                "add {out}, {out}, {x1}",
                "str {out}, [{sums}], #4",
                // a' = the right column as the next output's kernel column 0.
                "ldr {a}, [{w}]",
                "smuad {a}, {x0}, {a}",
                "ldr {x1}, [{w}, #12]",
                "smlabb {a}, {x2}, {x1}, {a}",
            ],
            read [r0 = rows[0].as_ptr(), r1 = rows[1].as_ptr(), r2 = rows[2].as_ptr()],
            advance [at = at],
            read [c = c, w = packed.as_ptr()],
            keep [a = a],
            advance [sums = sums.as_mut_ptr()],
            count n,
            scratch [x0, x1, x2, out],
            options(nostack),
        );
    }
    Some([a, b])
}

/// The asm loops' packed weights ([`packed_weights`]), if the last of the `columns` input
/// columns they read from `at` (one every `c` bytes) lies inside all three rows.
#[cfg(autoscaler_smlad)]
#[inline(always)]
fn asm_weights(
    rows: &[&[i8]; 3],
    at: usize,
    c: usize,
    columns: usize,
    w: &[i32; 9],
    correction: i32,
) -> Option<[i32; 6]> {
    // No overflow: `Taps::sums` passes at most the columns from `at` to its rows' end (its
    // `inside` outputs), so `last` is below a row's length. Checked multiplies cost 0.1 % of
    // the MCU model on the M7 (one call per channel and row).
    let last = at + columns.checked_sub(1)? * c;
    rows.iter()
        .all(|r| last < r.len())
        .then(|| packed_weights(w, correction))
}

/// The asm loops' weights: `p_j = (w[j], w[3 + j])` (kernel column j's top two taps, i16
/// halves), `(w[6], w[7])`, `w[8]` and the correction.
#[cfg(autoscaler_smlad)]
fn packed_weights(w: &[i32; 9], correction: i32) -> [i32; 6] {
    let half = |lo: i32, hi: i32| (lo & 0xffff) | (hi << 16);
    [
        half(w[0], w[3]),
        half(w[1], w[4]),
        half(w[2], w[5]),
        half(w[6], w[7]),
        w[8],
        correction,
    ]
}

/// Kernel column `j`'s three taps on one input column `x` (top to bottom).
#[inline(always)]
fn column(w: &[i32; 9], j: usize, x: [i32; 3]) -> i32 {
    w[j] * x[0] + w[3 + j] * x[1] + w[6 + j] * x[2]
}

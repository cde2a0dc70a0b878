//! The graph's non-conv map ops on HWC int8 frames (NUMERICS.md §11): bilinear upsampling to
//! another map's size, channel concat and add, each over a region of its output map.
//!
//! Like the conv kernels they compute exactly the region asked for, read only taps inside the
//! input frames and return [`Error::KernelShape`] rather than touch anything outside a buffer.

use crate::error::Error;
use crate::graph::Requant;
use crate::map::{Frame, Interval, MapMut, Rect};
use crate::numerics::{bilinear_weights, blend_rows, clamp_i8, requantize, Rescale, Tap, TapWalk};
use crate::pyramid::{second_tap, tap};

pub use crate::map::MapRef;

/// `out`'s layout check: `region` inside the frame and the buffer.
fn writable(out: &[i8], frame: &Frame, region: &Rect) -> bool {
    region.area() == 0
        || (frame.rect().contains(region) && frame.len().is_some_and(|n| n <= out.len()))
}

/// Resamples `input` to an `out_w × out_h` map over `region` (NUMERICS.md §11 upsample: §3's
/// bilinear rule on `q − z`, the output keeping the input's `(s, z)`). The weights sum to 2²⁰,
/// so the rule's result `z + ((Σ w·(q − z) + 2¹⁹) >> 20)` is `(Σ w·q + 2¹⁹) >> 20` for every
/// `z`: the zero point needs no argument.
///
/// # Errors
/// [`Error::KernelShape`] if a tap lies outside the input frame, `region` outside the output
/// map or frame, channels differ, or a buffer is short.
pub fn upsample_region(
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
) -> Result<(), Error> {
    upsample_region_with(input, output, region, &mut [])
}

/// [`upsample_region`] with working memory for runs of pixels, the same bytes: each run's
/// source columns are blended vertically once into `columns`, then each
/// value takes two of them instead of four corners. A run is as many pixels (up to 16) as
/// `columns` holds source columns for, less one; with room for fewer than two columns (an
/// empty slice) every pixel takes its four corners.
///
/// # Errors
/// As [`upsample_region`].
pub fn upsample_region_with(
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
    columns: &mut [i32],
) -> Result<(), Error> {
    upsample(input, output, region, columns)
}

/// [`upsample_region_with`], inlined whole on the hosts: a run compiles it inside a vector kernel's
/// [`crate::conv::ConvKernel`] `lanes` function, for the kernel's registers.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub(crate) fn upsample(
    input: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
    columns: &mut [i32],
) -> Result<(), Error> {
    let (out_frame, out_w, out_h) = (&output.frame, output.width, output.height);
    let output = &mut *output.data;
    let c = out_frame.channels;
    if region.area() == 0 {
        return Ok(());
    }
    let first = (
        tap(region.x.start, input.width, out_w),
        tap(region.y.start, input.height, out_h),
    );
    let last = (
        tap(region.x.end - 1, input.width, out_w),
        tap(region.y.end - 1, input.height, out_h),
    );
    let reads = Rect {
        x: Interval {
            start: first.0.i0,
            end: last.0.i1 + 1,
        },
        y: Interval {
            start: first.1.i0,
            end: last.1.i1 + 1,
        },
    };
    if input.frame.channels != c
        || region.x.end > out_w
        || region.y.end > out_h
        || !input.holds(&reads)
        || !writable(output, out_frame, region)
    {
        return Err(Error::KernelShape);
    }
    let fx0 = input.frame.x0;
    fn pixel(row: &[i8], x: usize, c: usize) -> Result<&[i8], Error> {
        row.get(x * c..x * c + c).ok_or(Error::KernelShape)
    }
    // Pixels per run: one source column more than pixels fits `columns` when up-sampling.
    let run = (columns.len() / c.max(1)).saturating_sub(1).min(MAX_RUN);
    for y in region.y.start..region.y.end {
        let ty = tap(y, input.height, out_h);
        let row = |iy: usize| {
            let at = input.frame.index(fx0, iy);
            input
                .data
                .get(at..at + input.frame.width * c)
                .ok_or(Error::KernelShape)
        };
        let (top, bottom) = (row(ty.i0)?, row(ty.i1)?);
        // One output pixel from its four source pixels, column taps `tx`.
        let corners = |dst: &mut [i8], tx: Tap| -> Result<(), Error> {
            let (x0, x1) = (tx.i0 - fx0, tx.i1 - fx0);
            let (v00, v01) = (pixel(top, x0, c)?, pixel(top, x1, c)?);
            let (v10, v11) = (pixel(bottom, x0, c)?, pixel(bottom, x1, c)?);
            blend(
                dst,
                [v00, v01, v10, v11],
                bilinear_weights(tx.lambda10, ty.lambda10),
            );
            Ok(())
        };
        let at = out_frame.index(region.x.start, y);
        let out_row = output
            .get_mut(at..at + region.x.len() * c)
            .ok_or(Error::KernelShape)?;
        if run < 1 {
            for (x, dst) in (region.x.start..region.x.end).zip(out_row.chunks_exact_mut(c)) {
                corners(dst, tap(x, input.width, out_w))?;
            }
            continue;
        }
        // One division per row for the taps, which then step by fixed amounts.
        let mut walk = TapWalk::new(region.x.start, input.width, out_w);
        let mut x = region.x.start;
        for out_run in out_row.chunks_mut(run * c) {
            let n = out_run.len() / c;
            // The run's source columns: from its first pixel's first tap to its last's second.
            let first = second_tap(walk.clone().next().ok_or(Error::KernelShape)?);
            let last = tap(x + n - 1, input.width, out_w);
            x += n;
            let (j0, j1) = (first.i0 - fx0, last.i1 - fx0);
            let span = (j1 + 1).saturating_sub(j0) * c;
            if span > columns.len() {
                // Not an up-sampling (a map resampled to a smaller size): corner by corner.
                for dst in out_run.chunks_exact_mut(c) {
                    corners(dst, second_tap(walk.next().ok_or(Error::KernelShape)?))?;
                }
                continue;
            }
            let source = j0 * c..j0 * c + span;
            let (Some(t), Some(b)) = (top.get(source.clone()), bottom.get(source)) else {
                return Err(Error::KernelShape);
            };
            let v = &mut columns[..span];
            blend_rows(v, t, b, ty.lambda10);
            #[cfg(autoscaler_smlad)]
            if c % 2 == 0 {
                let held = ColumnRecords::new(v, c, fx0 + j0);
                blend_columns_run(out_run, &held, &mut walk, n, c / 2)?;
                continue;
            }
            for dst in out_run.chunks_exact_mut(c) {
                let t = second_tap(walk.next().ok_or(Error::KernelShape)?);
                let column = |i: usize| {
                    let at = i.checked_sub(fx0 + j0).ok_or(Error::KernelShape)? * c;
                    v.get(at..at + c).ok_or(Error::KernelShape)
                };
                blend_columns(dst, column(t.i0)?, column(t.i1)?, t.lambda10);
            }
        }
    }
    Ok(())
}

/// A run's vertically blended source columns ([`blend_rows`]) as the Armv7E-M run nests read
/// them: `channels` words a column, from source index `first` on. Both run nests, this module's
/// and fusion's, make their per-pixel records here.
#[cfg(autoscaler_smlad)]
pub(crate) struct ColumnRecords<'a> {
    base: usize,
    first: usize,
    held: usize,
    column_bytes: usize,
    /// The records' addresses stay valid while the columns are borrowed.
    columns: core::marker::PhantomData<&'a [i32]>,
}

#[cfg(autoscaler_smlad)]
impl<'a> ColumnRecords<'a> {
    /// The columns of `columns`, `channels` words each, the first one source index `first`'s.
    #[inline]
    pub(crate) fn new(columns: &'a [i32], channels: usize, first: usize) -> ColumnRecords<'a> {
        ColumnRecords {
            base: columns.as_ptr() as usize,
            first,
            held: columns.len().checked_div(channels).unwrap_or(0),
            column_bytes: 4 * channels,
            columns: core::marker::PhantomData,
        }
    }

    /// The record `[v0, v1, 1024 − λx, λx]` of tap `t`: the addresses of its two columns and
    /// their weights. Tested once here, so that the nest need not: `first ≤ i0 ≤ i1` and
    /// `i1`'s column held.
    ///
    /// # Errors
    /// [`Error::KernelShape`] if a column of the tap is not held.
    #[inline]
    pub(crate) fn record(&self, t: Tap) -> Result<[i32; 4], Error> {
        let (d0, d1) = (t.i0.wrapping_sub(self.first), t.i1.wrapping_sub(self.first));
        if d0 > d1 || d1 >= self.held {
            return Err(Error::KernelShape);
        }
        let at = |d: usize| (self.base + self.column_bytes * d) as i32;
        let lx = t.lambda10.min(1024) as i32;
        Ok([at(d0), at(d1), 1024 - lx, lx])
    }
}

/// The Armv7E-M loop nest over a run of pixels by [`ColumnRecords`], which this module's
/// up-sampling and fusion's up-sampled scales share: for each pixel, `$record` loads its record
/// by one LDM into r0–r3 (columns, weights; fusion adds the attention in r4) and the pairs
/// count into r5; then each pass over two values takes their bilinear samples
/// `(1024 − λx)·v0 + λx·v1 + r9` into r10, r11 (r12, lr as temporaries), which `$value` turns
/// into the op's output. The pixel count and the pairs live at `[sp, #4]` and `[sp, #8]` (r0,
/// r1 on entry), `[sp]` holds r5 on entry for a `$record` that keeps its record pointer there;
/// the 16 bytes are the nest's own and restored. r2, reloaded by the next LDM, counts the
/// pixels down: 6 instructions a pixel with the record pointer in a register, 8 on the stack.
#[cfg(autoscaler_smlad)]
macro_rules! column_run_nest {
    (record: [$($record:literal),*], value: [$($value:literal),*], $($operands:tt)*) => {
        core::arch::asm!(
            "sub sp, sp, #16",
            "str r5, [sp]",
            "str r0, [sp, #4]",
            "str r1, [sp, #8]",
            "3:",
            $($record,)*
            "2:",
            "ldrd r10, r11, [r0], #8",
            "ldrd r12, lr, [r1], #8",
            "mla r10, r10, r2, r9",
            "mla r11, r11, r2, r9",
            "mla r10, r12, r3, r10",
            "mla r11, lr, r3, r11",
            $($value,)*
            "subs r5, r5, #1",
            "bne 2b",
            "ldr r2, [sp, #4]",
            "subs r2, r2, #1",
            "str r2, [sp, #4]",
            "bne 3b",
            "add sp, sp, #16",
            out("r2") _,
            out("r3") _,
            out("r10") _,
            out("r11") _,
            out("r12") _,
            out("lr") _,
            $($operands)*
        )
    };
}
#[cfg(autoscaler_smlad)]
pub(crate) use column_run_nest;

/// [`blend_columns`] for the next `pixels` of a run on Armv7E-M, [`column_run_nest`]: pixel
/// `p`'s `2·pairs` channels are the next bytes of `dst`, its columns and weights the record of
/// `walk`'s next tap ([`ColumnRecords::record`]). The per-value loop is
/// [`blend_columns_by_2`]'s; a pixel costs 6 instructions of the nest besides making its
/// record, where a call per pixel cost about 60 on the M7.
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
#[inline(never)]
fn blend_columns_run(
    dst: &mut [i8],
    held: &ColumnRecords<'_>,
    walk: &mut TapWalk,
    pixels: usize,
    pairs: usize,
) -> Result<(), Error> {
    let pixels = pixels.min(MAX_RUN);
    let mut records = [[0i32; 4]; MAX_RUN];
    for rec in &mut records[..pixels] {
        *rec = held.record(second_tap(walk.next().ok_or(Error::KernelShape)?))?;
    }
    if pixels == 0 || pairs == 0 || dst.len() < pixels * 2 * pairs {
        return Ok(());
    }
    // SAFETY: `pixels ≥ 1` records and `pairs ≥ 1`: reads each record's four words (of
    // `records`), then `2·pairs` words at each of its column addresses (inside the run's blended
    // columns, word-aligned, as LDRD needs: `ColumnRecords`), and writes `pixels·2·pairs ≤
    // dst.len()` bytes of `dst`. r4 the record pointer, r8 the output, r9 the rounding term;
    // the nest's stack is its own and restored; flags clobbered (SUBS).
    unsafe {
        column_run_nest!(
            record: ["ldm r4!, {{r0, r1, r2, r3}}", "ldr r5, [sp, #8]"],
            value: [
                "ssat r10, #8, r10, asr #20",
                "ssat r11, #8, r11, asr #20",
                "strb r11, [r8, #1]",
                "strb r10, [r8], #2"
            ],
            inout("r0") pixels => _,
            inout("r1") pairs => _,
            inout("r4") records.as_ptr() => _,
            out("r5") _,
            inout("r8") dst.as_mut_ptr() => _,
            in("r9") 1i32 << 19,
        );
    }
    Ok(())
}

/// Most pixels in one run of [`upsample_region_with`].
const MAX_RUN: usize = 16;

/// One output pixel's channels from two vertically blended source columns
/// ([`blend_rows`]): `(s + 2¹⁹) >> 20` of the sample `s = (1024 − λx)·v0 + λx·v1`, which is
/// [`blend`]'s four-corner sample exactly.
// Out of line on Cortex-M (its register allocation, measured); inlined elsewhere, so that
// up-sampling compiles inside a vector kernel's `lanes` function with its features.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn blend_columns(dst: &mut [i8], v0: &[i32], v1: &[i32], lx: u32) {
    let lx = lx.min(1024) as i32;
    let n = dst.len().min(v0.len()).min(v1.len());
    let (dst, v0, v1) = (&mut dst[..n], &v0[..n], &v1[..n]);
    #[cfg(autoscaler_smlad)]
    let done = blend_columns_by_2(dst, v0, v1, lx);
    #[cfg(not(autoscaler_smlad))]
    let done = 0;
    for ((d, &a), &b) in dst[done..].iter_mut().zip(&v0[done..]).zip(&v1[done..]) {
        crate::arch::keep_rolled();
        *d = clamp_i8(((1024 - lx) * a + lx * b + (1 << 19)) >> 20, -128);
    }
}

/// [`blend_columns`] on Armv7E-M for the first `2·⌊n/2⌋` of its `n` values (returned): two a
/// pass, by LDRD, MLA with the rounding term as its first addend, and SSAT with the shift: 6
/// instructions a value where the compiled loop took 9. The same integers (|(1024 − λx)·v0 +
/// λx·v1| ≤ 2²⁷: no wrap).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn blend_columns_by_2(dst: &mut [i8], v0: &[i32], v1: &[i32], lx: i32) -> usize {
    crate::arch::in_groups(dst.len().min(v0.len()).min(v1.len()), 2, |pairs| {
        // SAFETY: reads `2·pairs` words of `v0` and `v1` (word-aligned, as LDRD needs) and
        // writes `2·pairs` bytes of `dst`, all within the slices (`pairs ≥ 1` is half the
        // shortest); the pointers and the count are the asm's own registers; no stack; flags
        // clobbered (SUBS).
        unsafe {
            crate::arch::counted_loop!(
                [
                    "ldrd {a0}, {a1}, [{v0}], #8",
                    "ldrd {b0}, {b1}, [{v1}], #8",
                    "mla {a0}, {a0}, {w0}, {round}",
                    "mla {a1}, {a1}, {w0}, {round}",
                    "mla {a0}, {b0}, {w1}, {a0}",
                    "mla {a1}, {b1}, {w1}, {a1}",
                    "ssat {a0}, #8, {a0}, asr #20",
                    "ssat {a1}, #8, {a1}, asr #20",
                    "strb {a1}, [{dst}, #1]",
                    "strb {a0}, [{dst}], #2",
                ],
                advance [dst = dst.as_mut_ptr(), v0 = v0.as_ptr(), v1 = v1.as_ptr()],
                count pairs,
                read [w0 = 1024 - lx, w1 = lx, round = 1i32 << 19],
                scratch [a0, a1, b0, b1],
                options(nostack),
            );
        }
    })
}

/// One output pixel's channels from its four corners' (NUMERICS.md §3 on `q − z`).
///
/// Its own frame: inlined into the pixel loop, the weights were spilled and reloaded for every
/// value (17 instructions a value on Cortex-M).
// Out of line on Cortex-M (its register allocation, measured); inlined elsewhere, so that
// up-sampling compiles inside a vector kernel's `lanes` function with its features.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn blend(dst: &mut [i8], [v00, v01, v10, v11]: [&[i8]; 4], [w00, w01, w10, w11]: [i32; 4]) {
    let corners = v00.iter().zip(v01).zip(v10).zip(v11);
    for (d, (((&a, &b), &p), &q)) in dst.iter_mut().zip(corners) {
        crate::arch::keep_rolled();
        // §3 on `q − z` with weights summing to 2²⁰ is the sample of the stored values
        // minus `z·2²⁰`, which the rounding shift turns into an exact `− z`.
        let s = w00 * i32::from(a) + w01 * i32::from(b) + w10 * i32::from(p) + w11 * i32::from(q);
        *d = clamp_i8((s + (1 << 19)) >> 20, -128);
    }
}

/// Requantizes one value to the output's parameters: `z_out + rq(x − z_x, M, n)` (unclamped).
#[inline]
fn to_output(x: i8, z_x: i8, q: Requant, z_out: i32) -> i32 {
    z_out.saturating_add(requantize(
        i32::from(x) - i32::from(z_x),
        q.multiplier,
        q.shift,
    ))
}

/// Concatenates the channels of `a` then `b` over `region` into `output` (NUMERICS.md §11):
/// each value `clamp(z_out + rq(x − z_x, M_x, n_x), −128, 127)`. `zeros` are `(z_a, z_b,
/// z_out)`.
///
/// # Errors
/// [`Error::KernelShape`] if an input frame lacks `region`, the output frame does, or the
/// output's channels are not the sum of the inputs'.
///
/// One requantization a value: the reference of [`concat_region_with`], which the engine calls.
pub fn concat_region(
    a: &MapRef<'_>,
    b: &MapRef<'_>,
    requant: [Requant; 2],
    zeros: (i8, i8, i8),
    output: &mut MapMut<'_>,
    region: &Rect,
) -> Result<(), Error> {
    let part_a = rescaled(requant[0], zeros.0, zeros.2);
    let part_b = rescaled(requant[1], zeros.1, zeros.2);
    concat(a, b, output, region, part_a, part_b)
}

/// Requantization tables of concat inputs (256 values each) that [`concat_region_with`] keeps
/// from call to call: eight, each found again by its `(M, n, z_x, z_out)` (2.1 KiB).
pub struct RequantTables {
    keys: [Option<(i32, u8, i8, i8)>; TABLES],
    tables: [[i8; 256]; TABLES],
    next: usize,
}

/// Tables [`RequantTables`] keeps: two per concat op of a model with four.
const TABLES: usize = 8;

impl RequantTables {
    /// No tables yet.
    pub const fn new() -> RequantTables {
        RequantTables {
            keys: [None; TABLES],
            tables: [[0; 256]; TABLES],
            next: 0,
        }
    }

    /// The table of `z_out + rq(x − z_x, M, n)` clamped, made where it is not kept yet (in
    /// place of the oldest).
    fn get(&mut self, q: Requant, z_x: i8, z_out: i8) -> &[i8; 256] {
        let key = Some((q.multiplier, q.shift, z_x, z_out));
        let slot = match self.keys.iter().position(|k| *k == key) {
            Some(slot) => slot,
            None => {
                let slot = self.next % TABLES;
                self.next = slot + 1;
                self.keys[slot] = key;
                fill_table(&mut self.tables[slot], q, z_x, z_out);
                slot
            }
        };
        &self.tables[slot]
    }
}

impl Default for RequantTables {
    fn default() -> Self {
        RequantTables::new()
    }
}

/// `t[x] = clamp(z_out + rq(x − z_x, M, n), −128, 127)` for every int8 `x` (NUMERICS.md §11's
/// concat requantization).
fn fill_table(t: &mut [i8; 256], q: Requant, z_x: i8, z_out: i8) {
    let every_value: [i8; 256] = core::array::from_fn(|i| i as u8 as i8);
    rescaled(q, z_x, z_out)(t, &every_value);
}

/// [`concat_region`] with its inputs' tables kept in `tables`, the same bytes: every value is
/// one table lookup, four at a time.
///
/// # Errors
/// As [`concat_region`].
pub fn concat_region_with(
    a: &MapRef<'_>,
    b: &MapRef<'_>,
    requant: [Requant; 2],
    zeros: (i8, i8, i8),
    output: &mut MapMut<'_>,
    region: &Rect,
    tables: &mut RequantTables,
) -> Result<(), Error> {
    let ta = *tables.get(requant[0], zeros.0, zeros.2);
    let tb = tables.get(requant[1], zeros.1, zeros.2);
    let part_b = |d: &mut [i8], s: &[i8]| look_up(d, s, tb);
    concat(a, b, output, region, |d, s| look_up(d, s, &ta), part_b)
}

/// Each value of `src` through `t` into `dst`, four at a time (one word load and store).
#[inline(always)]
fn look_up(dst: &mut [i8], src: &[i8], t: &[i8; 256]) {
    let at = |v: u32, byte: u32| t[((v >> (8 * byte)) & 0xff) as usize] as u8;
    let mut d4 = dst.chunks_exact_mut(4);
    let mut s4 = src.chunks_exact(4);
    for (d, s) in d4.by_ref().zip(s4.by_ref()) {
        let v = u32::from_le_bytes([s[0] as u8, s[1] as u8, s[2] as u8, s[3] as u8]);
        let [p, q, r, w] = [at(v, 0), at(v, 1), at(v, 2), at(v, 3)];
        d.copy_from_slice(&[p as i8, q as i8, r as i8, w as i8]);
    }
    for (d, &v) in d4.into_remainder().iter_mut().zip(s4.remainder()) {
        *d = t[usize::from(v as u8)];
    }
}

/// `clamp(z_out + rq(x − z_x, M, n))` for each value, by `Rescale`'s short path where it
/// applies (the same integers as `requantize`).
fn rescaled(q: Requant, z_x: i8, z_out: i8) -> impl Fn(&mut [i8], &[i8]) {
    let rescale = Rescale::new(q.multiplier, q.shift);
    let z_out = i32::from(z_out);
    move |dst, src| {
        for (d, &v) in dst.iter_mut().zip(src) {
            let x = i32::from(v) - i32::from(z_x);
            *d = clamp_i8(z_out.saturating_add(rescale.apply(x)), -128);
        }
    }
}

/// The row walk of both concats; `convert_a` and `convert_b` turn one pixel's channels of each
/// input into the output's (a closure each, so that the table path compiles to its own loop).
fn concat(
    a: &MapRef<'_>,
    b: &MapRef<'_>,
    output: &mut MapMut<'_>,
    region: &Rect,
    convert_a: impl Fn(&mut [i8], &[i8]),
    convert_b: impl Fn(&mut [i8], &[i8]),
) -> Result<(), Error> {
    let out_frame = &output.frame;
    let output = &mut *output.data;
    let (ca, cb) = (a.frame.channels, b.frame.channels);
    if out_frame.channels != ca + cb
        || !a.holds(region)
        || !b.holds(region)
        || !writable(output, out_frame, region)
    {
        return Err(Error::KernelShape);
    }
    // A row's pixels are consecutive in every frame (ring frames too): one index per row and
    // map, then each pixel's channels by chunks (per-pixel indexing was a third of the op on
    // Cortex-M).
    let (x0, n) = (region.x.start, region.x.len());
    for y in region.y.start..region.y.end {
        let row = |frame: &Frame, c: usize| {
            let at = frame.index(x0, y);
            at..at + n * c
        };
        let dst = output
            .get_mut(row(out_frame, ca + cb))
            .ok_or(Error::KernelShape)?;
        let sa = a.data.get(row(&a.frame, ca)).ok_or(Error::KernelShape)?;
        let sb = b.data.get(row(&b.frame, cb)).ok_or(Error::KernelShape)?;
        let pixels = dst
            .chunks_exact_mut(ca + cb)
            .zip(sa.chunks_exact(ca.max(1)))
            .zip(sb.chunks_exact(cb.max(1)));
        for ((dst, sa), sb) in pixels {
            let (da, db) = dst.split_at_mut(ca);
            convert_a(da, sa);
            convert_b(db, sb);
        }
    }
    Ok(())
}

/// `a + b` over `region` into `output` (NUMERICS.md §11):
/// `z_out + rq(a − z_a, M_a, n_a) + rq(b − z_b, M_b, n_b)`, clamped to `[z_out, 127]` with
/// `relu`, `[−128, 127]` without. `zeros` are `(z_a, z_b, z_out)`.
///
/// # Errors
/// [`Error::KernelShape`] if a frame lacks `region` or the channels differ.
pub fn add_region(
    a: &MapRef<'_>,
    b: &MapRef<'_>,
    requant: [Requant; 2],
    zeros: (i8, i8, i8),
    relu: bool,
    output: &mut MapMut<'_>,
    region: &Rect,
) -> Result<(), Error> {
    let out_frame = &output.frame;
    let output = &mut *output.data;
    let c = out_frame.channels;
    if a.frame.channels != c
        || b.frame.channels != c
        || !a.holds(region)
        || !b.holds(region)
        || !writable(output, out_frame, region)
    {
        return Err(Error::KernelShape);
    }
    let z_out = i32::from(zeros.2);
    let lo = if relu { zeros.2 } else { -128 };
    for y in region.y.start..region.y.end {
        for x in region.x.start..region.x.end {
            let at = out_frame.index(x, y);
            let (ia, ib) = (a.frame.index(x, y), b.frame.index(x, y));
            for ch in 0..c {
                let va = to_output(a.data[ia + ch], zeros.0, requant[0], z_out);
                let vb = requantize(
                    i32::from(b.data[ib + ch]) - i32::from(zeros.1),
                    requant[1].multiplier,
                    requant[1].shift,
                );
                output[at + ch] = clamp_i8(va.saturating_add(vb), lo);
            }
        }
    }
    Ok(())
}

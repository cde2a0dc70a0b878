//! Up-sampling of every scale's features to the output grid and their fusion into int8
//! descriptors (NUMERICS.md §5, §7).

use crate::attention::weight_at;
#[cfg(autoscaler_smlad)]
use crate::error::ensure;
use crate::error::Error;
use crate::format::{FusionRecord, Variant};
use crate::map::{Frame, Interval, Rect};
use crate::numerics::{
    bilinear_weights, blend_rows, clamp_i8, fuse_term, upsample_q4, Rescale, Tap, TapWalk,
    MAX_SCALES, Q15_ONE,
};
#[cfg(autoscaler_smlad)]
use crate::ops::{column_run_nest, ColumnRecords};
use crate::pyramid::{second_tap, tap};

/// Sums of a run of pixels: 16 pixels of 32 channels, 2 of the 256 a valid model may have.
const RUN_SUMS: usize = 512;

/// Most pixels in a run.
const MAX_RUN: usize = 16;

/// Most feature channels (a valid model has at most 256).
const MAX_FUSE_CHANNELS: usize = 256;

/// One scale's kept features for a tile: the region `Q_k` of `F_k` and the level size.
#[derive(Debug, Clone, Copy)]
pub struct ScaleFeatures<'a> {
    /// Stored features (int8, `C` channels), laid out as `frame`.
    pub data: &'a [i8],
    /// The stored region of the level's map.
    pub frame: Frame,
    /// Level width.
    pub level_w: usize,
    /// Level height.
    pub level_h: usize,
}

/// One scale's two source rows for an output row: element offsets of their first stored
/// column, and the row weight `λy`.
#[derive(Clone, Copy, Default)]
struct Rows {
    top: usize,
    bottom: usize,
    ly: u32,
}

/// `acc[c] (+)= a · u_c` for one scale (NUMERICS.md §5, §7), `u_c = upsample_q4(Σ w·v) − 16·z_F`
/// over the four corners' channel rows; `first` starts the sum (no zeroing pass).
///
/// The cases: at a scale whose level is the output size the taps are the identity
/// (`w = [2²⁰, 0, 0, 0]`) and along a source row the bottom weights are 0: one or two corners
/// instead of four, the same integers.
// Out of line on Cortex-M (its register allocation, measured); inlined elsewhere, so that the
// fusion compiles inside a vector kernel's `lanes` function with its features.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn add_scale(acc: &mut [i32], first: bool, a: u16, corners: [&[i8]; 4], w: [i32; 4], z_q4: i32) {
    let [w00, w01, w10, w11] = w;
    // Element by element: an array `==` became a `memcmp` call on Cortex-M.
    if w00 == 1 << 20 && w01 == 0 && w10 == 0 && w11 == 0 {
        // upsample_q4(2²⁰·v) = 16·v exactly.
        each(acc, first, a, corners, |v, _, _, _| {
            16 * i32::from(v) - z_q4
        });
    } else {
        // `upsample_q4(V) − z_q4 = (V + 2¹⁵ − z_q4·2¹⁶) >> 16` exactly (the subtracted term is
        // a multiple of 2¹⁶, and |V| ≤ 2²⁷, |z_q4·2¹⁶| ≤ 2²⁷ cannot overflow): one constant
        // register for both, where two were one more than the loop's registers on Cortex-M.
        let round = (1 << 15) - (z_q4 << 16);
        debug_assert_eq!(upsample_q4(0).wrapping_sub(z_q4), round >> 16);
        if w10 == 0 && w11 == 0 {
            each(acc, first, a, corners, |v00, v01, _, _| {
                (w00 * i32::from(v00) + w01 * i32::from(v01) + round) >> 16
            });
        } else {
            each(acc, first, a, corners, |v00, v01, v10, v11| {
                // §5 samples `F − z_F`; with weights summing to 2²⁰ that is the sample of the
                // stored values minus `z_F·2²⁰`, which the `>> 16` turns into an exact
                // `− 16·z_F`: one multiply-accumulate per corner, no per-value offset.
                let sample = w00 * i32::from(v00)
                    + w01 * i32::from(v01)
                    + w10 * i32::from(v10)
                    + w11 * i32::from(v11);
                (sample + round) >> 16
            });
        }
    }
}

/// [`add_scale`]'s channel loop for one way of sampling `u`.
#[inline(always)]
fn each(
    acc: &mut [i32],
    first: bool,
    a: u16,
    [r00, r01, r10, r11]: [&[i8]; 4],
    u: impl Fn(i8, i8, i8, i8) -> i32,
) {
    let values = acc.iter_mut().zip(r00).zip(r01).zip(r10).zip(r11);
    // All terms are wrapping i32 (NUMERICS.md §5, §7): the same integers in any order.
    if first {
        for ((((t, &v00), &v01), &v10), &v11) in values {
            crate::arch::keep_rolled();
            *t = fuse_term(0, a, u(v00, v01, v10, v11));
        }
    } else {
        for ((((t, &v00), &v01), &v10), &v11) in values {
            crate::arch::keep_rolled();
            *t = fuse_term(*t, a, u(v00, v01, v10, v11));
        }
    }
}

/// One scale's row of a tile, as [`add_scale_run`] walks it.
struct ScaleRow<'a, 'f> {
    scale: &'a ScaleFeatures<'f>,
    rows: Rows,
    /// The scale's taps along the row, from the run's first pixel on.
    walk: &'a mut TapWalk,
}

/// [`add_scale`] for consecutive output pixels of a row: pixel `p`'s sums are
/// `acc[p·C..(p + 1)·C]`, its attention weight the Q15 weight number `at + p·step` of
/// `weights = (attention, at, step)` (`None`: 1.0). `columns` is room for the run's
/// vertically blended source columns.
///
/// Why a run per call: called per pixel and scale, the taps, the four corner slices and the
/// weights went through memory as arguments, with the call's own frame and checks, about 200
/// instructions per pixel and scale on Cortex-M.
///
/// Why in two passes where the scale is up-sampled: the corner weights are products,
/// `w = (1024 − λx, λx) ⊗ (1024 − λy, λy)`, so the sample is exactly
/// `(1024 − λx)·V[i0] + λx·V[i1]` with `V[j] = (1024 − λy)·top[j] + λy·bottom[j]` (|V| ≤ 2¹⁷, no
/// rounding between): each source column is blended vertically once for the two or four
/// output pixels that read it, and the per-value loop has two corners to load, not four
/// (19 instructions a value on the M7, with spills, before; `tests/firmware/profile.sh`).
// Out of line on Cortex-M (its register allocation, measured); inlined elsewhere, so that the
// fusion compiles inside a vector kernel's `lanes` function with its features.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn add_scale_run(
    acc: &mut [i32],
    channels: usize,
    first: bool,
    weights: Option<(&[i8], usize, usize)>,
    row: ScaleRow<'_, '_>,
    z_q4: i32,
    columns: &mut [i32],
) -> Result<(), Error> {
    let (s, r, c) = (row.scale, row.rows, channels);
    let zero = Tap {
        i0: 0,
        i1: 0,
        lambda10: 0,
    };
    // The run's taps in an array: taking them from the walk as the pixel loops go, with the
    // first and last found ahead by cloned walks (as `upsample_region_with` does), measured
    // 0.7 % more for the MCU model on the M7 than this array and its zeroing.
    let mut taps = [zero; MAX_RUN];
    let n = (acc.len() / c.max(1)).min(MAX_RUN);
    let n = row.walk.fill(&mut taps[..n], second_tap);
    let taps = &taps[..n];
    let (Some(first_tap), Some(last_tap)) = (taps.first(), taps.last()) else {
        return Ok(());
    };
    let weight = |p: usize| match weights {
        Some((attention, at, step)) => weight_at(attention, at + p * step),
        None => Q15_ONE as u16,
    };
    let local = |x: usize| x.checked_sub(s.frame.x0).ok_or(Error::KernelShape);
    let (j0, j1) = (first_tap.i0, last_tap.i1);
    let span = (j1 + 1).saturating_sub(j0) * c;
    let identity = r.ly == 0 && taps.iter().all(|t| t.lambda10 == 0);
    if !identity && span <= columns.len() && j1 >= j0 {
        let at = local(j0)? * c;
        let top = s
            .data
            .get(r.top + at..r.top + at + span)
            .ok_or(Error::KernelShape)?;
        let bottom = s
            .data
            .get(r.bottom + at..r.bottom + at + span)
            .ok_or(Error::KernelShape)?;
        let columns = &mut columns[..span];
        blend_rows(columns, top, bottom, r.ly);
        // As in `add_scale`: `upsample_q4(V) − z_q4 = (V + 2¹⁵ − z_q4·2¹⁶) >> 16` exactly.
        let round = (1 << 15) - (z_q4 << 16);
        #[cfg(autoscaler_smlad)]
        if c % 2 == 0 && acc.len() >= n * c {
            let held = ColumnRecords::new(columns, c, j0);
            return add_columns_run(&mut acc[..n * c], &held, taps, weight, c / 2, round, first);
        }
        for (p, (acc, t)) in acc.chunks_exact_mut(c).zip(taps).enumerate() {
            let column = |i: usize| {
                let at = i.checked_sub(j0).ok_or(Error::KernelShape)? * c;
                columns.get(at..at + c).ok_or(Error::KernelShape)
            };
            let (v0, v1) = (column(t.i0)?, column(t.i1)?);
            let lx = t.lambda10.min(1024) as i32;
            add_columns(acc, v0, v1, (1024 - lx, lx, round), weight(p), first);
        }
        return Ok(());
    }
    // A scale at the output's size: each pixel's features are the next ones of one row.
    if identity && taps.iter().enumerate().all(|(p, t)| t.i0 == j0 + p) {
        let at = r.top + local(j0)? * c;
        let src = s.data.get(at..at + n * c).ok_or(Error::KernelShape)?;
        #[cfg(autoscaler_smlad)]
        if let Some((attention, at, step)) = weights {
            // Every pixel's weight inside `attention`: the last one's two bytes.
            let last = (n - 1).checked_mul(step).and_then(|d| d.checked_add(at));
            let fits = last.is_some_and(|last| last < attention.len() / 2);
            if c % 2 == 0 && acc.len() >= n * c && fits {
                let weights = &attention[2 * at..];
                return add_level_run(
                    &mut acc[..n * c],
                    src,
                    weights,
                    2 * step,
                    c / 2,
                    z_q4,
                    first,
                );
            }
        }
        for (p, (acc, src)) in acc.chunks_exact_mut(c).zip(src.chunks_exact(c)).enumerate() {
            add_level(acc, src, z_q4, weight(p), first);
        }
        return Ok(());
    }
    // A level larger than the output (a factor `num/den < 1`): a run may read more source
    // columns than `columns` holds, so corner by corner.
    for (p, (acc, t)) in acc.chunks_exact_mut(c).zip(taps).enumerate() {
        let (x0, x1) = (local(t.i0)? * c, local(t.i1)? * c);
        let corner = |i: usize| s.data.get(i..i + c).ok_or(Error::KernelShape);
        let corners = [
            corner(r.top + x0)?,
            corner(r.top + x1)?,
            corner(r.bottom + x0)?,
            corner(r.bottom + x1)?,
        ];
        let w = bilinear_weights(t.lambda10, r.ly);
        add_scale(acc, first, weight(p), corners, w, z_q4);
    }
    Ok(())
}

/// [`requantize_into`]'s short path on Armv7E-M for the first `2·⌊n/2⌋` of its `n` values
/// (returned): two a pass, by LDRD, SMMLA with the rounding term, ASR and SSAT, 5.5
/// instructions a value where the compiled loop took 7. The same integers
/// ([`ShortRescale::apply`](crate::numerics::ShortRescale::apply)).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn requantize_by_2(d: &mut [i8], acc: &[i32], short: &crate::numerics::ShortRescale) -> usize {
    let (multiplier, round, shift) = short.parts();
    crate::arch::in_groups(d.len().min(acc.len()), 2, |pairs| {
        // SAFETY: reads `2·pairs` words of `acc` (word-aligned, as LDRD needs) and writes
        // `2·pairs` bytes of `d`, all within the slices (`pairs ≥ 1` is half the shorter); the
        // pointers and the count are the asm's own registers; no stack; flags clobbered (SUBS).
        unsafe {
            crate::arch::counted_loop!(
                [
                    "ldrd {a}, {b}, [{acc}], #8",
                    crate::numerics::short_rescale_pair!(),
                    "strb {b}, [{d}, #1]",
                    "strb {a}, [{d}], #2",
                ],
                advance [acc = acc.as_ptr(), d = d.as_mut_ptr()],
                count pairs,
                read [m = multiplier, round = round, shift = shift],
                scratch [a, b],
                options(nostack),
            );
        }
    })
}

/// One pixel's channels of a scale at the output's size: `acc (+)= a · (16·v − z_q4)`, since
/// `upsample_q4(2²⁰·v) = 16·v` exactly (`add_scale`'s identity case); `first` starts the sum.
#[inline(always)]
fn add_level(acc: &mut [i32], src: &[i8], z_q4: i32, a: u16, first: bool) {
    let n = acc.len().min(src.len());
    let (acc, src) = (&mut acc[..n], &src[..n]);
    #[cfg(autoscaler_smlad)]
    let done = add_level_by_2(acc, src, z_q4, i32::from(a), first);
    #[cfg(not(autoscaler_smlad))]
    let done = 0;
    let values = acc[done..].iter_mut().zip(&src[done..]);
    if first {
        for (sum, &v) in values {
            crate::arch::keep_rolled();
            *sum = fuse_term(0, a, 16 * i32::from(v) - z_q4);
        }
    } else {
        for (sum, &v) in values {
            crate::arch::keep_rolled();
            *sum = fuse_term(*sum, a, 16 * i32::from(v) - z_q4);
        }
    }
}

/// [`add_level`] on Armv7E-M for the first `2·⌊n/2⌋` of its `n` values (returned): two a
/// pass, by LDRSB, RSB with the shift, MUL or MLA and LDRD/STRD, 4.5 and 5 instructions a
/// value where the compiled loops took 6 and 7. The same integers (MUL and MLA wrap as
/// [`fuse_term`] does).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn add_level_by_2(acc: &mut [i32], src: &[i8], z_q4: i32, a: i32, first: bool) -> usize {
    // The loop, with `$load` (the running sums into `s0`, `s1`) and `$sum` (the terms `x0`,
    // `x1` into them) for the first scale or the others.
    macro_rules! pairs_loop {
        ($pairs:expr, [$($load:literal),*], [$($sum:literal),*]) => {
            crate::arch::counted_loop!(
                [
                    "ldrsb {x0}, [{src}], #1",
                    "ldrsb {x1}, [{src}], #1",
                    $($load,)*
                    "rsb {x0}, {z}, {x0}, lsl #4",
                    "rsb {x1}, {z}, {x1}, lsl #4",
                    $($sum,)*
                    "strd {s0}, {s1}, [{acc}], #8",
                ],
                advance [acc = acc.as_mut_ptr(), src = src.as_ptr()],
                count $pairs,
                read [z = z_q4, a = a],
                scratch [x0, x1, s0, s1],
                options(nostack),
            )
        };
    }
    crate::arch::in_groups(acc.len().min(src.len()), 2, |pairs| {
        // SAFETY (both loops): reads `2·pairs` bytes of `src` (and words of `acc` without
        // `first`) and writes `2·pairs` words of `acc`, all within the slices (`pairs ≥ 1` is
        // half the shorter; `acc` word-aligned, as LDRD/STRD need); the pointers and the count
        // are the asm's own registers; no stack; flags clobbered (SUBS).
        unsafe {
            if first {
                pairs_loop!(pairs, [], ["mul {s0}, {x0}, {a}", "mul {s1}, {x1}, {a}"]);
            } else {
                pairs_loop!(
                    pairs,
                    ["ldrd {s0}, {s1}, [{acc}]"],
                    ["mla {s0}, {x0}, {a}, {s0}", "mla {s1}, {x1}, {a}, {s1}"]
                );
            }
        }
    })
}

/// One pixel's channels from two vertically blended source columns `v0`, `v1` with
/// `(w0, w1, round)`: `acc (+)= a · ((w0·v0 + w1·v1 + round) >> 16)` (`first` starts the sum).
#[inline(always)]
fn add_columns(
    acc: &mut [i32],
    v0: &[i32],
    v1: &[i32],
    (w0, w1, round): (i32, i32, i32),
    a: u16,
    first: bool,
) {
    let n = acc.len().min(v0.len()).min(v1.len());
    let (acc, v0, v1) = (&mut acc[..n], &v0[..n], &v1[..n]);
    #[cfg(autoscaler_smlad)]
    let done = add_columns_by_2(acc, v0, v1, (w0, w1, round), i32::from(a), first);
    #[cfg(not(autoscaler_smlad))]
    let done = 0;
    let values = acc[done..].iter_mut().zip(&v0[done..]).zip(&v1[done..]);
    if first {
        for ((sum, &v0), &v1) in values {
            crate::arch::keep_rolled();
            *sum = fuse_term(0, a, (w0 * v0 + w1 * v1 + round) >> 16);
        }
    } else {
        for ((sum, &v0), &v1) in values {
            crate::arch::keep_rolled();
            *sum = fuse_term(*sum, a, (w0 * v0 + w1 * v1 + round) >> 16);
        }
    }
}

/// [`add_columns`] on Armv7E-M for the first `2·⌊n/2⌋` of its `n` values (returned): two a
/// pass, by LDRD/STRD, MLA and ASR, 7 instructions a value where the compiled loop took 10.
/// The same integers: MLA is the wrapping multiply-add of [`fuse_term`] and the sample's
/// exact i32 sum (|w·v| ≤ 2²⁷).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn add_columns_by_2(
    acc: &mut [i32],
    v0: &[i32],
    v1: &[i32],
    (w0, w1, round): (i32, i32, i32),
    a: i32,
    first: bool,
) -> usize {
    // The loop, with `$load` (the running sums into `y0`, `y1` once the sample no longer needs
    // them) and `$sum` (the terms `a·x0`, `a·x1` into them) for the first scale or the others.
    macro_rules! pairs_loop {
        ($pairs:expr, [$($load:literal),*], [$($sum:literal),*]) => {
            crate::arch::counted_loop!(
                [
                    "ldrd {x0}, {x1}, [{v0}], #8",
                    "ldrd {y0}, {y1}, [{v1}], #8",
                    "mla {x0}, {x0}, {w0}, {round}",
                    "mla {x1}, {x1}, {w0}, {round}",
                    "mla {x0}, {y0}, {w1}, {x0}",
                    "mla {x1}, {y1}, {w1}, {x1}",
                    $($load,)*
                    "asr {x0}, {x0}, #16",
                    "asr {x1}, {x1}, #16",
                    $($sum,)*
                    "strd {y0}, {y1}, [{acc}], #8",
                ],
                advance [acc = acc.as_mut_ptr(), v0 = v0.as_ptr(), v1 = v1.as_ptr()],
                count $pairs,
                read [w0 = w0, w1 = w1, round = round, a = a],
                scratch [x0, x1, y0, y1],
                options(nostack),
            )
        };
    }
    crate::arch::in_groups(acc.len().min(v0.len()).min(v1.len()), 2, |pairs| {
        // SAFETY (both loops): reads `2·pairs` words of `v0`, `v1` (and of `acc` without
        // `first`) and writes `2·pairs` words of `acc`, all within the slices (`pairs ≥ 1` is
        // half the shortest) and word-aligned (LDRD/STRD need 4); the pointers and the count
        // are the asm's own registers; no stack; flags clobbered (SUBS).
        unsafe {
            if first {
                pairs_loop!(pairs, [], ["mul {y0}, {x0}, {a}", "mul {y1}, {x1}, {a}"]);
            } else {
                pairs_loop!(
                    pairs,
                    ["ldrd {y0}, {y1}, [{acc}]"],
                    ["mla {y0}, {x0}, {a}, {y0}", "mla {y1}, {x1}, {a}, {y1}"]
                );
            }
        }
    })
}

/// `$nest!([$load], [$sum])` of the Armv7E-M run nests below for the first scale (each
/// pixel's sums in r12, lr start at the term: MUL of the values r10, r11 by the attention r4)
/// or the others (the running sums loaded from `[r8]` first: LDRD, then MLA).
#[cfg(autoscaler_smlad)]
macro_rules! first_or_rest {
    ($nest:ident, $first:expr) => {
        if $first {
            $nest!([], ["mul r12, r10, r4", "mul lr, r11, r4"]);
        } else {
            $nest!(
                ["ldrd r12, lr, [r8]"],
                ["mla r12, r10, r4, r12", "mla lr, r11, r4, lr"]
            );
        }
    };
}

/// [`add_columns`] for a run of pixels on Armv7E-M, [`column_run_nest`]: pixel `p`'s `2·pairs`
/// sums are the next ones of `acc`, its columns, weights and attention the record
/// `[v0, v1, 1024 − λx, λx, a]` of `taps[p]` ([`ColumnRecords::record`]) and `a = weight(p)`.
/// The per-value loop is [`add_columns_by_2`]'s; a pixel costs 8 instructions of the nest
/// besides making its record, where a call per pixel cost about 70 on the M7 in slicing, checks
/// and operand set-up.
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
#[inline(never)]
fn add_columns_run(
    acc: &mut [i32],
    held: &ColumnRecords<'_>,
    taps: &[Tap],
    weight: impl Fn(usize) -> u16,
    pairs: usize,
    round: i32,
    first: bool,
) -> Result<(), Error> {
    let mut records = [[0i32; 5]; MAX_RUN];
    let pixels = taps.len().min(MAX_RUN);
    for (p, (rec, &t)) in records.iter_mut().zip(&taps[..pixels]).enumerate() {
        let [v0, v1, w0, w1] = held.record(t)?;
        *rec = [v0, v1, w0, w1, i32::from(weight(p))];
    }
    if pixels == 0 || pairs == 0 {
        return Ok(());
    }
    ensure(acc.len() >= pixels * 2 * pairs)?;
    // The nest, with `$load` (the running sums into r12, lr once the sample no longer needs
    // them) and `$sum` (the terms into them) for the first scale or the others. Every register
    // is taken (r4 the attention, r8 the sums, r9 the rounding term), so the record pointer
    // lives at `[sp]`.
    macro_rules! nest {
        ([$($load:literal),*], [$($sum:literal),*]) => {
            column_run_nest!(
                record: [
                    "ldr r5, [sp]",
                    "ldm r5!, {{r0, r1, r2, r3, r4}}",
                    "str r5, [sp]",
                    "ldr r5, [sp, #8]"
                ],
                value: [
                    $($load,)*
                    "asr r10, r10, #16",
                    "asr r11, r11, #16",
                    $($sum,)*
                    "strd r12, lr, [r8], #8"
                ],
                inout("r0") pixels => _,
                inout("r1") pairs => _,
                out("r4") _,
                inout("r5") records.as_ptr() => _,
                inout("r8") acc.as_mut_ptr() => _,
                in("r9") round,
            )
        };
    }
    // SAFETY: `pixels ≥ 1` records and `pairs ≥ 1`: reads each record's five words (of
    // `records`), then `2·pairs` words at each of its column addresses (inside the run's blended
    // columns, word-aligned, as LDRD needs: `ColumnRecords`) and, without `first`, as many of
    // `acc`, and writes `pixels·2·pairs ≤ acc.len()` words of `acc` (word-aligned, as
    // LDRD/STRD need); the nest's stack is its own and restored; flags clobbered (SUBS).
    unsafe { first_or_rest!(nest, first) }
    Ok(())
}

/// [`add_level`] for a run of pixels on Armv7E-M, one asm loop nest: pixel `p`'s `2·pairs`
/// sums are the next ones of `acc`, its features the next `2·pairs` bytes of `src`, its Q15
/// attention the halfword at byte `p·weight_step` of `weights`. The per-value loop is
/// [`add_level_by_2`]'s; a pixel costs 5 instructions of the nest, where a call per pixel cost
/// about 40 on the M7. [`Error::Internal`] if a pixel's sums or weight lie outside `acc` or
/// `weights` (the caller tests that they do not).
#[cfg(autoscaler_smlad)]
#[allow(unsafe_code)]
fn add_level_run(
    acc: &mut [i32],
    src: &[i8],
    weights: &[i8],
    weight_step: usize,
    pairs: usize,
    z_q4: i32,
    first: bool,
) -> Result<(), Error> {
    let values = 2 * pairs;
    let pixels = src.len().checked_div(values).unwrap_or(0);
    if pixels == 0 {
        return Ok(());
    }
    // The caller's run: every pixel's sums and its weight's two bytes inside.
    let last = (pixels - 1).checked_mul(weight_step);
    ensure(acc.len() >= pixels * values && last.is_some_and(|l| l + 2 <= weights.len()))?;
    // The nest, with `$load` and `$sum` as in `add_level_by_2`. Registers: r0 the pixels left,
    // r1 the features, r2 the weight step, r3 the weight pointer, r4 the weight, r5 the pairs
    // left (reset from the stack), r8 the sums, r9 the zero point, r10–r12 and lr the values.
    macro_rules! nest {
        ([$($load:literal),*], [$($sum:literal),*]) => {
            core::arch::asm!(
                "sub sp, sp, #8",
                "str r5, [sp]",
                "3:",
                "ldrh r4, [r3]",
                "add r3, r3, r2",
                "ldr r5, [sp]",
                "2:",
                "ldrsb r10, [r1], #1",
                "ldrsb r11, [r1], #1",
                $($load,)*
                "rsb r10, r9, r10, lsl #4",
                "rsb r11, r9, r11, lsl #4",
                $($sum,)*
                "strd r12, lr, [r8], #8",
                "subs r5, r5, #1",
                "bne 2b",
                "subs r0, r0, #1",
                "bne 3b",
                "add sp, sp, #8",
                inout("r0") pixels => _,
                inout("r1") src.as_ptr() => _,
                in("r2") weight_step,
                inout("r3") weights.as_ptr() => _,
                out("r4") _,
                inout("r5") pairs => _,
                inout("r8") acc.as_mut_ptr() => _,
                in("r9") z_q4,
                out("r10") _,
                out("r11") _,
                out("r12") _,
                out("lr") _,
            )
        };
    }
    // SAFETY: `pixels ≥ 1` and `pairs ≥ 1`: reads `pixels·2·pairs ≤ src.len()` bytes of
    // `src`, the halfword at `p·weight_step` of `weights` for each pixel `p` (the last one
    // inside: tested above; LDRH may be unaligned) and, without `first`, the sums it writes:
    // `pixels·2·pairs ≤ acc.len()` words of `acc` (word-aligned, as LDRD/STRD need); the 8
    // bytes below the stack pointer are its own and restored; flags clobbered (SUBS).
    unsafe { first_or_rest!(nest, first) }
    Ok(())
}

/// `D = clamp(rq(acc, M_D, n_D), −128, 127)` of a pixel's sums into `d`.
// Out of line on Cortex-M (its register allocation, measured); inlined elsewhere, so that the
// fusion compiles inside a vector kernel's `lanes` function with its features.
#[cfg_attr(autoscaler_mclass, inline(never))]
#[cfg_attr(not(autoscaler_mclass), inline(always))]
fn requantize_into(d: &mut [i8], acc: &[i32], rescale: &Rescale) {
    match rescale.short() {
        Some(short) => {
            let n = d.len().min(acc.len());
            #[cfg(autoscaler_smlad)]
            let done = requantize_by_2(&mut d[..n], &acc[..n], &short);
            #[cfg(not(autoscaler_smlad))]
            let done = 0;
            for (o, &t) in d[done..n].iter_mut().zip(&acc[done..n]) {
                crate::arch::keep_rolled();
                *o = clamp_i8(short.apply(t), -128);
            }
        }
        None => {
            for (o, &t) in d.iter_mut().zip(acc) {
                *o = clamp_i8(rescale.apply(t), -128);
            }
        }
    }
}

/// What [`fuse_tile`] fuses: `scales` (each one's kept features for the tile, `channels`
/// channels), the model's `variant` and `fusion` record, the tile's `attention` and the output
/// size `width × height`.
#[derive(Debug, Clone, Copy)]
pub struct FuseInput<'s, 'a> {
    /// The model variant.
    pub variant: Variant,
    /// Every scale's kept features for the tile (at most [`MAX_SCALES`]).
    pub scales: &'s [ScaleFeatures<'a>],
    /// Feature channels `C` of each scale.
    pub channels: usize,
    /// The fusion record (`z_F`, `M_D`, `n_D`).
    pub fusion: &'s FusionRecord,
    /// K Q15 weights per tile pixel as written by [`crate::attention::softmax_tile`] (ignored
    /// unless `variant` is attention).
    pub attention: &'s [i8],
    /// Output width.
    pub width: usize,
    /// Output height.
    pub height: usize,
}

/// Fuses the tile `tile` of a `width × height` output (NUMERICS.md §7) into `out`
/// (row-major over the tile, `descriptor channels` per pixel):
/// `acc = Σ_k a_k · u_k` with `u_k = (V_k + 2¹⁵) >> 16` the Q4 up-sampled `F_k − z_F` and `a_k`
/// the Q15 attention (`a = 32768` for single and concat, whose concat puts scale `k` in
/// channels `k·C..(k+1)·C`), then `D = clamp(rq(acc, M_D, n_D), −128, 127)`.
///
/// # Errors
/// [`Error::KernelShape`] if a scale's frame lacks a tap the tile needs or a buffer is short.
pub fn fuse_tile(input: &FuseInput<'_, '_>, tile: &Rect, out: &mut [i8]) -> Result<(), Error> {
    fuse(input, tile, out)
}

/// [`fuse_tile`], inlined whole on the hosts: the run's fuse stage compiles it inside a vector kernel's
/// [`crate::conv::ConvKernel`] `lanes` function, for the kernel's registers.
#[cfg_attr(not(autoscaler_mclass), inline(always))]
pub(crate) fn fuse(input: &FuseInput<'_, '_>, tile: &Rect, out: &mut [i8]) -> Result<(), Error> {
    let FuseInput {
        variant,
        scales,
        channels,
        fusion,
        attention,
        width,
        height,
    } = *input;
    let k_count = scales.len();
    let dc = match variant {
        Variant::Concat => channels * k_count,
        _ => channels,
    };
    if k_count == 0
        || k_count > MAX_SCALES
        || tile.x.end > width
        || tile.y.end > height
        || tile.area() * dc > out.len()
        || (variant == Variant::Attention && tile.area() * 2 * k_count > attention.len())
        || scales
            .iter()
            .any(|s| s.frame.channels != channels || s.frame.len().is_none_or(|n| n > s.data.len()))
    {
        return Err(Error::KernelShape);
    }
    // Every tap the tile reads must be stored (checked once at the tile's corners: taps are
    // monotone in the output index).
    for s in scales {
        let fr = s.frame.rect();
        for (x, y) in [
            (tile.x.start, tile.y.start),
            (tile.x.end.saturating_sub(1), tile.y.end.saturating_sub(1)),
        ] {
            let tx = tap(x, s.level_w, width);
            let ty = tap(y, s.level_h, height);
            let inside = |v: usize, iv: &Interval| v >= iv.start && v < iv.end;
            if tile.area() != 0
                && !(inside(tx.i0, &fr.x)
                    && inside(tx.i1, &fr.x)
                    && inside(ty.i0, &fr.y)
                    && inside(ty.i1, &fr.y))
            {
                return Err(Error::KernelShape);
            }
        }
    }
    let z_q4 = 16 * i32::from(fusion.feature_zero);
    let rescale = Rescale::new(fusion.multiplier, fusion.shift);
    let mut acc_buf = [0i32; RUN_SUMS];
    // A run's source columns: at most one more than its pixels at an up-sampled scale.
    let mut columns = [0i32; RUN_SUMS + MAX_FUSE_CHANNELS];
    // Pixels per run: every scale's contribution to a run of pixels is one call.
    let run = (RUN_SUMS / channels).clamp(1, MAX_RUN);
    let mut rows = [Rows::default(); MAX_SCALES];
    let mut walks: [TapWalk; MAX_SCALES] = core::array::from_fn(|_| TapWalk::new(0, 0, 0));
    let mut pixel = 0;
    for y in tile.y.start..tile.y.end {
        for (k, s) in scales.iter().enumerate() {
            let ty = tap(y, s.level_h, height);
            let f = &s.frame;
            rows[k] = Rows {
                top: f.index(f.x0, ty.i0),
                bottom: f.index(f.x0, ty.i1),
                ly: ty.lambda10,
            };
            walks[k] = TapWalk::new(tile.x.start, s.level_w, width);
        }
        let mut x = tile.x.start;
        while x < tile.x.end {
            let n = run.min(tile.x.end - x);
            let acc = acc_buf.get_mut(..n * channels).ok_or(Error::KernelShape)?;
            let d = out
                .get_mut(pixel * dc..(pixel + n) * dc)
                .ok_or(Error::KernelShape)?;
            for (k, (s, walk)) in scales.iter().zip(walks.iter_mut()).enumerate() {
                let row = ScaleRow {
                    scale: s,
                    rows: rows[k],
                    walk,
                };
                match variant {
                    Variant::Attention => {
                        let weights = Some((attention, pixel * k_count + k, k_count));
                        add_scale_run(acc, channels, k == 0, weights, row, z_q4, &mut columns)?;
                    }
                    Variant::Single | Variant::Concat => {
                        add_scale_run(acc, channels, true, None, row, z_q4, &mut columns)?;
                        for (d, acc) in d.chunks_exact_mut(dc).zip(acc.chunks_exact(channels)) {
                            requantize_into(
                                &mut d[k * channels..(k + 1) * channels],
                                acc,
                                &rescale,
                            );
                        }
                    }
                }
            }
            if variant == Variant::Attention {
                for (d, acc) in d.chunks_exact_mut(dc).zip(acc.chunks_exact(channels)) {
                    requantize_into(d, acc, &rescale);
                }
            }
            x += n;
            pixel += n;
        }
    }
    Ok(())
}

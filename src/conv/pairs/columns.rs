//! The Pairs kernel's im2col columns straight from the input bytes (pixel pairs' interleaved
//! words of `x − z_in`, see the parent module's layouts), without the portable i16 `gather`
//! where the layer's shape allows: the RGB first layers, 1×1 layers and 3×3 layers whose
//! `C_in` is a multiple of 4; on Armv7E-M the widening in asm.

use super::LANES;
/// Four input bytes (4 channels of one tap) as the word of `x − z_in` [`word`](super::word) makes (each
/// lane's `x − z` is in `[−255, 255]`, so a halfword holds it exactly). Armv7E-M widens whole
/// runs of words in [`widen_into`]'s asm instead.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn word_of_bytes(b: &[i8], z_pair: u32) -> i64 {
    let v = match *b {
        [a, b, c, d] => u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8]),
        _ => return 0,
    };
    let (even, odd) = widen_pairs(v, z_pair);
    (u64::from(even) | (u64::from(odd) << 32)) as i64
}

/// Bytes 0 and 2 of `v`, then bytes 1 and 3, sign-extended to halfwords, each less the
/// halfwords of `z_pair` (`z` in both): what SXTB16 (plain and `ror #8`) and SSUB16 compute.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn widen_pairs(v: u32, z_pair: u32) -> (u32, u32) {
    let z = i32::from(z_pair as u16 as i16);
    let lane = |shift: u32| (i32::from((v >> shift) as u8 as i8) - z) as u32 & 0xffff;
    (lane(0) | (lane(16) << 16), lane(8) | (lane(24) << 16))
}

/// Where one output row's patches come from: the input bytes, the element offsets (of the
/// frame's first column, `x0`) of the patch's input rows (`None`: outside the map), the map's
/// width `in_w`, and `z_in` in both halfwords.
#[derive(Clone, Copy)]
pub(super) struct Source<'a> {
    pub(super) input: &'a [i8],
    pub(super) rows: &'a [Option<usize>],
    pub(super) x0: usize,
    pub(super) in_w: usize,
    pub(super) z_pair: u32,
}

/// Padded taps of a 3×3 patch of 3 channels (an RGB first layer): 27 rounded up to a word.
pub(super) const RGB_PATCH: usize = 28;

/// [`column()`] for a 3×3 conv of 3 input channels (the first layers of an RGB model): the patch's
/// 27 bytes, 9 per tap row (contiguous in the input row), are assembled in `bytes` (taps outside
/// the map read `z_in`, as does the tail past 27), then widened four at a time like [`column()`]'s
/// words: the same words as [`gather`](super::super::gather) and [`word`](super::word) give.
///
/// Why: through the i16 [`gather`](super::super::gather) the patch cost about 400 instructions a pixel on Cortex-M
/// (an element loop per row and `memset` calls for the borders), 3 % of the MCU model.
#[inline(always)]
pub(super) fn rgb_column(
    cols: &mut [i64],
    j: usize,
    src: &Source<'_>,
    x: usize,
    bytes: &mut [i8; RGB_PATCH],
) {
    let Source {
        input,
        rows,
        x0,
        in_w,
        z_pair,
    } = *src;
    let z = z_pair as u16 as i8;
    #[cfg(autoscaler_smlad)]
    if let (&[Some(r0), Some(r1), Some(r2)], Some(left)) =
        (rows, x.checked_sub(1).filter(|&l| l + 3 <= in_w))
    {
        let at = (left - x0) * 3;
        let row = |r: usize| input.get(r + at..r + at + 9);
        if let (Some(a), Some(b), Some(c)) = (row(r0), row(r1), row(r2)) {
            if cols.len() >= 2 * RGB_PATCH / LANES {
                rgb_inside(cols, j, [a, b, c], z_pair);
                return;
            }
        }
    }
    for (ky, &row) in rows.iter().enumerate().take(3) {
        let dst = &mut bytes[9 * ky..9 * ky + 9];
        let whole = x.checked_sub(1).filter(|&l| l + 3 <= in_w);
        match (row, whole) {
            (Some(row), Some(left)) => {
                let at = row + (left - x0) * 3;
                match input.get(at..at + 9) {
                    Some(src) => dst.copy_from_slice(src),
                    None => dst.fill(z),
                }
            }
            (Some(row), None) => {
                for (kx, tap) in dst.chunks_exact_mut(3).enumerate() {
                    let ix = (x + kx).wrapping_sub(1);
                    // Left of the map `ix` wraps past `in_w`: no tap.
                    let src = ix.checked_sub(x0).filter(|_| ix < in_w).and_then(|d| {
                        let at = row + d * 3;
                        input.get(at..at + 3)
                    });
                    match src {
                        Some(src) => tap.copy_from_slice(src),
                        None => tap.fill(z),
                    }
                }
            }
            (None, _) => dst.fill(z),
        }
    }
    widen_into(cols, j, bytes, z_pair);
}

/// [`rgb_column`] for a patch inside the map on Armv7E-M: its 7 words straight from the 9
/// bytes of each tap row (word-sized loads, unaligned where they fall; the words that span two
/// rows joined by ORR and PKHBT; the tail tap `z_in`), each widened into slot `j` as
/// [`widen_into`] does: 49 instructions a pixel, where assembling the 28 bytes first took
/// about 130.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn rgb_inside(cols: &mut [i64], j: usize, [a, b, c]: [&[i8]; 3], z_pair: u32) {
    if cols.len() < 2 * RGB_PATCH / LANES || a.len() < 9 || b.len() < 9 || c.len() < 9 {
        return;
    }
    macro_rules! widen {
        () => {
            concat!(
                "sxtb16 {e}, {x}\n",
                "sxtb16 {o}, {x}, ror #8\n",
                "ssub16 {e}, {e}, {z}\n",
                "ssub16 {o}, {o}, {z}\n",
                "strd {e}, {o}, [{dst}], #16\n",
            )
        };
    }
    // SAFETY: reads bytes 0..9 of `a`, `b` and `c` (each at least 9 long: tested above; LDR
    // and LDRH may be unaligned on M-profile cores) and writes the 8-byte slot `j & 1` of the
    // first 7 word pairs of `cols` (at least 14 words: tested above); registers only
    // otherwise; no stack; flags clobbered (SSUB16's GE bits).
    unsafe {
        core::arch::asm!(
            "ldr {x}, [{a}]",
            widen!(),
            "ldr {x}, [{a}, #4]",
            widen!(),
            "ldrb {x}, [{a}, #8]",
            "ldr {t}, [{b}]",
            "orr {x}, {x}, {t}, lsl #8",
            widen!(),
            "ldr {x}, [{b}, #3]",
            widen!(),
            "ldrh {x}, [{b}, #7]",
            "ldrh {t}, [{c}]",
            "pkhbt {x}, {x}, {t}, lsl #16",
            widen!(),
            "ldr {x}, [{c}, #2]",
            widen!(),
            "ldrh {x}, [{c}, #6]",
            "ldrb {t}, [{c}, #8]",
            "orr {x}, {x}, {t}, lsl #16",
            "orr {x}, {x}, {z}, lsl #24",
            widen!(),
            a = in(reg) a.as_ptr(),
            b = in(reg) b.as_ptr(),
            c = in(reg) c.as_ptr(),
            dst = inout(reg) cols.as_mut_ptr().add(j & 1) => _,
            z = in(reg) z_pair,
            x = out(reg) _,
            t = out(reg) _,
            e = out(reg) _,
            o = out(reg) _,
            options(nostack),
        );
    }
}

/// Slot `j` (0 or 1) of each pixel-pair word pair of `cols` from the next 4 of `bytes`
/// ([`word_of_bytes`]), for as many as both hold.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn widen_into(cols: &mut [i64], j: usize, bytes: &[i8], z_pair: u32) {
    for (d, b) in cols.chunks_exact_mut(2).zip(bytes.chunks_exact(LANES)) {
        d[j & 1] = word_of_bytes(b, z_pair);
    }
}

/// [`widen_into`] on Armv7E-M: one loop of 8 instructions a word (a load, two SXTB16, two
/// SSUB16, one STRD into the slot), where the compiled one took 10 and its iterator set-up more
/// again per call: the im2col columns were about 10 % of the MCU model's instructions.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn widen_into(cols: &mut [i64], j: usize, bytes: &[i8], z_pair: u32) {
    let words = (cols.len() / 2).min(bytes.len() / LANES);
    if words == 0 {
        return;
    }
    // SAFETY: reads `4·words ≤ bytes.len()` bytes of `bytes` a word at a time (unaligned LDR is
    // allowed on M-profile cores) and writes the 8-byte slot `j & 1` of `words ≤ cols.len() / 2`
    // pairs of `cols` (STRD of an 8-aligned i64, 16 bytes a pair); the pointers and count are
    // the asm's own registers; no stack; flags clobbered (SUBS; SSUB16's GE bits).
    unsafe {
        core::arch::asm!(
            "2:",
            "ldr {x}, [{src}], #4",
            "sxtb16 {e}, {x}",
            "sxtb16 {o}, {x}, ror #8",
            "ssub16 {e}, {e}, {z}",
            "ssub16 {o}, {o}, {z}",
            "strd {e}, {o}, [{dst}], #16",
            "subs {n}, {n}, #1",
            "bne 2b",
            src = inout(reg) bytes.as_ptr() => _,
            dst = inout(reg) cols.as_mut_ptr().add(j & 1) => _,
            n = inout(reg) words => _,
            z = in(reg) z_pair,
            x = out(reg) _,
            e = out(reg) _,
            o = out(reg) _,
            options(nostack),
        );
    }
}

/// A block of `n` pixels of a 1×1 conv, `cin` channels each, whose inputs start at element
/// `first`, one every `step`.
#[derive(Clone, Copy)]
pub(super) struct Pointwise {
    pub(super) first: usize,
    pub(super) step: usize,
    pub(super) cin: usize,
    pub(super) n: usize,
}

/// The columns of a block of `n` pixels of a 1×1 conv, `C_in` a multiple of 4, whose inputs
/// start at `first` in `input`, one every `step` bytes: each pixel's `C_in / 4` channel words
/// ([`widen_into`]); the tail words past them are the caller's (zero for the call). `false`,
/// with nothing written, unless every input lies inside `input`.
///
/// Why apart from [`column()`]: a 1×1 conv's patch is one run of bytes that always lies inside the
/// map, and most of the MCU model's dense layers are 1×1; the tap loop's tests and index
/// arithmetic cost more than the widening itself for their 12 to 64 channels.
#[inline(always)]
pub(super) fn pointwise_columns(
    columns: &mut [i64],
    pair: usize,
    input: &[i8],
    run: Pointwise,
    z_pair: u32,
) -> bool {
    let Pointwise {
        first,
        step,
        cin,
        n,
    } = run;
    let end = (n - 1)
        .checked_mul(step)
        .and_then(|last| first.checked_add(last)?.checked_add(cin));
    let Some(src) = end.and_then(|end| input.get(first..end)) else {
        return false;
    };
    let words = 2 * (cin / LANES);
    if n.div_ceil(2) * pair > columns.len() || words > pair {
        return false;
    }
    for (j, at) in (0..n).zip((0..).step_by(step)) {
        let p = (j / 2) * pair;
        widen_into(&mut columns[p..p + words], j, &src[at..at + cin], z_pair);
    }
    true
}

/// Slot `j` (0 or 1) of a pixel pair's interleaved column words straight from the input bytes,
/// for `C_in` a multiple of 4 (each word then holds 4 channels of one tap): the same words as
/// [`gather`](super::super::gather) and [`word`](super::word) give for the patch centred on input column `x` of the rows whose
/// element offsets (of the frame's first column) are `rows` (`None`: outside the map).
#[inline(always)]
pub(super) fn column(cols: &mut [i64], j: usize, src: &Source<'_>, x: usize, cin: usize) {
    let Source {
        input,
        rows,
        x0,
        in_w,
        z_pair,
    } = *src;
    let k = rows.len();
    let (half, per_tap) = (k / 2, cin / LANES);
    let mut at = 0;
    for &row in rows {
        // A patch row inside the map is `k·C_in` consecutive input bytes: one widening run.
        if let Some(row) = row {
            let whole = x.checked_sub(half).filter(|&left| left + k <= in_w);
            if let Some(left) = whole {
                let i = row + (left - x0) * cin;
                let dst = cols.get_mut(2 * at..2 * (at + k * per_tap));
                if let (Some(dst), Some(src)) = (dst, input.get(i..i + k * cin)) {
                    widen_into(dst, j, src, z_pair);
                    at += k * per_tap;
                    continue;
                }
            }
        }
        for kx in 0..k {
            let ix = (x + kx).wrapping_sub(half);
            let dst = cols.get_mut(2 * at..2 * (at + per_tap)).unwrap_or(&mut []);
            let src = match row {
                Some(row) if ix < in_w => {
                    let i = row + (ix - x0) * cin;
                    input.get(i..i + cin)
                }
                _ => None,
            };
            match src {
                Some(src) => widen_into(dst, j, src, z_pair),
                None => {
                    for d in dst.chunks_exact_mut(2) {
                        d[j & 1] = 0;
                    }
                }
            }
            at += per_tap;
        }
    }
    for d in cols
        .get_mut(2 * at..)
        .unwrap_or(&mut [])
        .chunks_exact_mut(2)
    {
        d[j & 1] = 0;
    }
}

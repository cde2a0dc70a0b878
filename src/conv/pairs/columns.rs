//! The Pairs kernel's im2col columns straight from the input bytes (pixel pairs' interleaved
//! words of `x − z_in`, see the parent module's layouts), without the portable i16 `gather`
//! where the layer's shape allows: the RGB first layers, 1×1 layers and 3×3 layers whose
//! `C_in` is a multiple of 4; on Armv7E-M the widening in asm.

use super::LANES;

use crate::error::{internal, Error};

/// Four input bytes (4 channels of one tap) as the word of `x − z_in` [`word`](super::word) makes (each
/// lane's `x − z` is in `[−255, 255]`, so a halfword holds it exactly). Armv7E-M widens whole
/// runs of words in [`widen_into`]'s asm instead.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn word_of_bytes(&[a, b, c, d]: &[i8; LANES], z_pair: u32) -> i64 {
    let v = u32::from_le_bytes([a as u8, b as u8, c as u8, d as u8]);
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

impl<'a> Source<'a> {
    /// The `len` input bytes from column `ix` (inside the map) of the row at element `row`,
    /// `cin` channels a pixel.
    ///
    /// # Errors
    /// [`Error::Internal`] where they are not all inside the frame's stored columns and the
    /// input (the frame's sizing guarantees they are).
    #[inline(always)]
    fn bytes(&self, row: usize, ix: usize, cin: usize, len: usize) -> Result<&'a [i8], Error> {
        let at = ix.checked_sub(self.x0).map(|dx| row + dx * cin);
        at.and_then(|at| self.input.get(at..at + len))
            .ok_or_else(internal)
    }
}

/// Padded taps of a 3×3 patch of 3 channels (an RGB first layer): 27 rounded up to a word.
pub(super) const RGB_PATCH: usize = 28;

/// Column words of one pixel pair of an RGB first layer: both pixels' [`RGB_PATCH`] taps.
const RGB_WORDS: usize = 2 * RGB_PATCH / LANES;

/// [`column()`] for a 3×3 conv of 3 input channels (the first layers of an RGB model): the patch's
/// 27 bytes, 9 per tap row (contiguous in the input row), are assembled in `bytes` (taps outside
/// the map read `z_in`, as does the tail past 27), then widened four at a time like [`column()`]'s
/// words: the same words as [`Im2col::gather`](super::super::Im2col::gather) and [`word`](super::word) give.
///
/// Why: through the i16 [`Im2col::gather`](super::super::Im2col::gather) the patch cost about 400 instructions a pixel on Cortex-M
/// (an element loop per row and `memset` calls for the borders), 3 % of the MCU model.
///
/// # Errors
/// [`Error::Internal`] if `cols` is not one pixel pair's words or a tap inside the map lies
/// outside the input (the frame's sizing guarantees neither).
#[inline(always)]
pub(super) fn rgb_column(
    cols: &mut [i64],
    j: usize,
    src: &Source<'_>,
    x: usize,
    bytes: &mut [i8; RGB_PATCH],
) -> Result<(), Error> {
    let cols: &mut [i64; RGB_WORDS] = cols.try_into().map_err(|_| internal())?;
    let z = src.z_pair as u16 as i8;
    // The tap columns `x − 1..x + 2`, where all three lie inside the map.
    let whole = x.checked_sub(1).filter(|&l| l + 3 <= src.in_w);
    #[cfg(autoscaler_smlad)]
    if let (&[Some(r0), Some(r1), Some(r2)], Some(left)) = (src.rows, whole) {
        let row = |r: usize| -> Result<&[i8; 9], Error> {
            src.bytes(r, left, 3, 9)?.try_into().map_err(|_| internal())
        };
        rgb_inside(cols, j, [row(r0)?, row(r1)?, row(r2)?], src.z_pair);
        return Ok(());
    }
    for (ky, &row) in src.rows.iter().enumerate().take(3) {
        let dst = &mut bytes[9 * ky..9 * ky + 9];
        match (row, whole) {
            (Some(row), Some(left)) => dst.copy_from_slice(src.bytes(row, left, 3, 9)?),
            (Some(row), None) => {
                for (kx, tap) in dst.chunks_exact_mut(3).enumerate() {
                    let ix = (x + kx).wrapping_sub(1);
                    // Left of the map `ix` wraps past `in_w`: no tap.
                    match ix < src.in_w {
                        true => tap.copy_from_slice(src.bytes(row, ix, 3, 3)?),
                        false => tap.fill(z),
                    }
                }
            }
            (None, _) => dst.fill(z),
        }
    }
    widen_into(cols, j, bytes, src.z_pair);
    Ok(())
}

/// [`rgb_column`] for a patch inside the map on Armv7E-M: its 7 words straight from the 9
/// bytes of each tap row (word-sized loads, unaligned where they fall; the words that span two
/// rows joined by ORR and PKHBT; the tail tap `z_in`), each widened into slot `j` as
/// [`widen_into`] does: 49 instructions a pixel, where assembling the 28 bytes first took
/// about 130.
#[cfg(autoscaler_smlad)]
#[inline(always)]
#[allow(unsafe_code)]
fn rgb_inside(cols: &mut [i64; RGB_WORDS], j: usize, [a, b, c]: [&[i8; 9]; 3], z_pair: u32) {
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
    // SAFETY: reads bytes 0..9 of `a`, `b` and `c` (9 bytes each, by their type; LDR and LDRH
    // may be unaligned on M-profile cores) and writes the 8-byte slot `j & 1` of the 7 word
    // pairs of `cols` (14 words, by its type); registers only otherwise; no stack; flags
    // clobbered (SSUB16's GE bits).
    unsafe {
        crate::arch::thumb_asm!(
            [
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
            ],
            read [a = a.as_ptr(), b = b.as_ptr(), c = c.as_ptr()],
            advance [dst = cols.as_mut_ptr().add(j & 1)],
            read [z = z_pair],
            scratch [x, t, e, o],
            options(nostack),
        );
    }
}

/// Slot `j` (0 or 1) of each pixel-pair word pair of `cols` from the next 4 of `bytes`
/// ([`word_of_bytes`]): every caller passes as many pairs as `bytes` has words.
#[cfg(not(autoscaler_smlad))]
#[inline(always)]
fn widen_into(cols: &mut [i64], j: usize, bytes: &[i8], z_pair: u32) {
    debug_assert_eq!(cols.len() / 2, bytes.len() / LANES);
    for (d, b) in cols.chunks_exact_mut(2).zip(bytes.as_chunks::<LANES>().0) {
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
    debug_assert_eq!(cols.len() / 2, bytes.len() / LANES);
    let words = (cols.len() / 2).min(bytes.len() / LANES);
    if words == 0 {
        return;
    }
    // SAFETY: reads `4·words ≤ bytes.len()` bytes of `bytes` a word at a time (unaligned LDR is
    // allowed on M-profile cores) and writes the 8-byte slot `j & 1` of `words ≤ cols.len() / 2`
    // pairs of `cols` (STRD of an 8-aligned i64, 16 bytes a pair); the pointers and count are
    // the asm's own registers; no stack; flags clobbered (SUBS; SSUB16's GE bits).
    unsafe {
        crate::arch::counted_loop!(
            [
                "ldr {x}, [{src}], #4",
                "sxtb16 {e}, {x}",
                "sxtb16 {o}, {x}, ror #8",
                "ssub16 {e}, {e}, {z}",
                "ssub16 {o}, {o}, {z}",
                "strd {e}, {o}, [{dst}], #16",
            ],
            advance [src = bytes.as_ptr(), dst = cols.as_mut_ptr().add(j & 1)],
            count words,
            read [z = z_pair],
            scratch [x, e, o],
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
/// [`Im2col::gather`](super::super::Im2col::gather) and [`word`](super::word) give for the patch centred on
/// input column `x` of `src`'s rows; the words past the patch's are zero taps.
///
/// # Errors
/// [`Error::Internal`] if `cols` cannot hold the patch or a tap inside the map lies outside
/// the input (the frame's and the block's sizing guarantee neither).
#[inline(always)]
pub(super) fn column(
    cols: &mut [i64],
    j: usize,
    src: &Source<'_>,
    x: usize,
    cin: usize,
) -> Result<(), Error> {
    let k = src.rows.len();
    let (half, per_tap) = (k / 2, cin / LANES);
    // The next tap's first word pair.
    let mut at = 0;
    for &row in src.rows {
        // A patch row inside the map is `k·C_in` consecutive input bytes: one widening run.
        let whole = x.checked_sub(half).filter(|&left| left + k <= src.in_w);
        if let (Some(row), Some(left)) = (row, whole) {
            let dst = next_taps(cols, &mut at, k * per_tap)?;
            widen_into(dst, j, src.bytes(row, left, cin, k * cin)?, src.z_pair);
            continue;
        }
        for kx in 0..k {
            let ix = (x + kx).wrapping_sub(half);
            let dst = next_taps(cols, &mut at, per_tap)?;
            match row {
                Some(row) if ix < src.in_w => {
                    widen_into(dst, j, src.bytes(row, ix, cin, cin)?, src.z_pair)
                }
                _ => zero_slot(dst, j),
            }
        }
    }
    zero_slot(cols.get_mut(2 * at..).ok_or_else(internal)?, j);
    Ok(())
}

/// The `words` word pairs of `cols` from pair `*at`, which then moves past them.
#[inline(always)]
fn next_taps<'c>(
    cols: &'c mut [i64],
    at: &mut usize,
    words: usize,
) -> Result<&'c mut [i64], Error> {
    let dst = cols
        .get_mut(2 * *at..2 * (*at + words))
        .ok_or_else(internal)?;
    *at += words;
    Ok(dst)
}

/// Slot `j` (0 or 1) of each word pair of `cols` a zero tap.
#[inline(always)]
fn zero_slot(cols: &mut [i64], j: usize) {
    for d in cols.chunks_exact_mut(2) {
        d[j & 1] = 0;
    }
}

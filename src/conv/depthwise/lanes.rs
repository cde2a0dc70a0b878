//! Depthwise 3×3 for the host vector kernels (NUMERICS.md §11, the same integers as the
//! channel-outer loop of `depthwise.rs`): one output pixel at a time, its channels in groups of
//! 16 lanes, then 8, 4 and 1, each group's nine taps summed in registers and requantized by
//! §8's output stage lane by lane.
//!
//! Why pixel-outer here, channel-outer on Cortex-M: in HWC maps a pixel's channels are
//! contiguous, so a group of 16 is one vector load per tap, one multiply-add per tap into 16
//! sums, and one vector output stage; the channel-outer loop's column walk is scalar (about 1
//! GMAC/s on the host, 24 % of the MCU model's time and 35 % of the mid model's). The code is
//! plain Rust written so that LLVM's vectorizer maps each group onto the vector registers of
//! the calling kernel's instruction set: each vector kernel runs [`by_lanes`] inside a function
//! compiled for its features (`conv/vnni.rs`, `conv/avx2.rs`; NEON is AArch64's baseline), so a
//! default build gets the vector code the CPU runs without a second copy of the loop.

use super::super::kernel::{Call, LaneOp};
use super::super::output::{OutLanes, Stage};
use super::super::Params;

use crate::error::Error;
use crate::format::LayerKind;
use crate::map::Rect;
use crate::numerics::clamp_i8;

/// Channels of one pass of the channel-vector loop over a row: the length of its per-channel
/// arrays (3.3 KiB of stack; 128 channels in one pass took 6.6 KiB, which put the tools'
/// entry points above issue 41's 64 KiB). Wider layers run in passes of this many channels.
const LANES_MAX: usize = 64;

/// [`by_lanes`] as a [`LaneOp`], for a vector kernel's [`super::super::kernel::Kernel::lanes`].
pub(crate) struct ByLanes<'a, 'b, 'r>(pub(crate) Call<'a, 'b>, pub(crate) &'r Rect);

impl LaneOp for ByLanes<'_, '_, '_> {
    type Out = Result<bool, Error>;
    #[inline(always)]
    fn run(self) -> Result<bool, Error> {
        by_lanes(self.0, self.1)
    }
}

/// One layer's constants, channel-innermost, for the groups' vector loads.
struct Lanes {
    /// Tap `t`'s weight of every channel (`[ky][kx]` order, as the blob's `[c][ky][kx]`).
    weights: [[i32; LANES_MAX]; 9],
    /// Every channel's [`Stage::lanes`]: bias, multiplier, rounding term, shift.
    stages: [[i32; LANES_MAX]; 4],
    out: OutLanes,
    z_in: i32,
    /// The pass's first channel and its channel count.
    first: usize,
    channels: usize,
}

/// One tap of one output pixel that lies inside the map: its row (0–2), its index in the
/// weights (`3·ky + kx`) and the offset of its pixel's first channel in that row.
#[derive(Clone, Copy, Default)]
struct Tap {
    row: usize,
    t: usize,
    at: usize,
}

/// The depthwise conv of `call` over `region`, `true` when done; `false`, with nothing written,
/// for a layer this loop does not take: a channel whose
/// rescale has no short path or into which `z_out` does not fold ([`super::super::output::Out::stage`]),
/// a residual term without its short path ([`super::super::output::Out::lanes`]) — none of them
/// in a calibrated model, all of them the channel-outer loop's.
///
/// # Errors
/// [`Error::KernelShape`] where a row or output the region needs lies outside its slice (the
/// caller's [`super::super::check_shapes`] has checked the shapes).
#[inline(always)]
fn by_lanes(call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
    let layer = call.params.layer;
    let rec = &layer.record;
    let c = usize::from(rec.out_channels);
    if rec.kind != LayerKind::Depthwise3x3 || usize::from(rec.in_channels) != c {
        return Ok(false);
    }
    // Every channel is checked before the first pass writes anything.
    let out = super::super::output::Out::of(layer);
    let mut channels = Params::of(layer).channels();
    if out.lanes().is_none()
        || !(0..c).all(|_| channels.next().and_then(|ch| out.stage(ch)).is_some())
    {
        return Ok(false);
    }
    let (dims, mut maps) = (call.dims, call.maps);
    let mut first = 0;
    while first < c && region.area() != 0 {
        let lanes =
            Lanes::of(layer, first, (c - first).min(LANES_MAX)).ok_or(Error::KernelShape)?;
        lanes.rows(dims, &mut maps, c, region)?;
        first += LANES_MAX;
    }
    Ok(true)
}

impl Lanes {
    /// This pass's channels of every output of `region`.
    #[inline(always)]
    fn rows(
        &self,
        dims: &super::super::ConvDims,
        maps: &mut super::super::Maps<'_, '_>,
        c: usize,
        region: &Rect,
    ) -> Result<(), Error> {
        let stride = dims.stride;
        let (x0, x1) = (region.x.start, region.x.end);
        let n_out = x1 - x0;
        // Input columns the region reads, clipped to the map, as the channel-outer loop cuts them.
        let lo = (stride * x0).saturating_sub(1);
        let hi = (stride * (x1 - 1) + 2).min(dims.in_w);
        for y in region.y.start..region.y.end {
            let mut rows: [&[i8]; 3] = [&[]; 3];
            let mut inside = [false; 3];
            for ky in 0..3 {
                if let Some(iy) = (stride * y + ky)
                    .checked_sub(1)
                    .filter(|&iy| iy < dims.in_h)
                {
                    let at = maps.in_frame.index(lo, iy);
                    rows[ky] = maps
                        .input
                        .get(at..at + (hi - lo) * c)
                        .ok_or(Error::KernelShape)?;
                    inside[ky] = true;
                }
            }
            let at = maps.out_frame.index(x0, y);
            let out_row = maps
                .output
                .get_mut(at..at + n_out * c)
                .ok_or(Error::KernelShape)?;
            let all_rows = inside.iter().all(|&inside| inside);
            for (dst, x) in out_row.chunks_exact_mut(c).zip(x0..x1) {
                let dst = dst.get_mut(self.first..).ok_or(Error::KernelShape)?;
                // A pixel whose nine taps all lie inside the map (most of them) reads them at
                // fixed offsets from its first: no list of taps to make.
                let left = (stride * x).checked_sub(1).filter(|&ix| ix + 2 < hi);
                if let (true, Some(left)) = (all_rows, left) {
                    self.pixel::<true>(&rows, &[], (left - lo) * c, c, dst)?;
                    continue;
                }
                // The taps inside the map: rows outside it and columns left or right of it weigh
                // nothing (§11), so they are left out of the sum.
                let mut taps = [Tap::default(); 9];
                let mut n = 0;
                for (row, _) in inside.iter().enumerate().filter(|(_, &inside)| inside) {
                    for kx in 0..3 {
                        if let Some(ix) = (stride * x + kx).checked_sub(1).filter(|&ix| ix < hi) {
                            taps[n] = Tap {
                                row,
                                t: 3 * row + kx,
                                at: (ix - lo) * c,
                            };
                            n += 1;
                        }
                    }
                }
                self.pixel::<false>(&rows, &taps[..n], 0, c, dst)?;
            }
        }
        Ok(())
    }

    /// This pass's channels of one output pixel in groups of 16, 8, 4 and 1: its nine taps
    /// from `at` on (`INSIDE`), or `taps`.
    #[inline(always)]
    fn pixel<const INSIDE: bool>(
        &self,
        rows: &[&[i8]; 3],
        taps: &[Tap],
        at: usize,
        c: usize,
        dst: &mut [i8],
    ) -> Result<(), Error> {
        let (n, mut o) = (self.channels, 0);
        while o + 16 <= n {
            self.group::<16, INSIDE>(rows, taps, at, c, o, dst)?;
            o += 16;
        }
        if o + 8 <= n {
            self.group::<8, INSIDE>(rows, taps, at, c, o, dst)?;
            o += 8;
        }
        if o + 4 <= n {
            self.group::<4, INSIDE>(rows, taps, at, c, o, dst)?;
            o += 4;
        }
        while o < n {
            self.group::<1, INSIDE>(rows, taps, at, c, o, dst)?;
            o += 1;
        }
        Ok(())
    }

    /// The constants of channels `first .. first + n` (`n ≤` [`LANES_MAX`]) of the depthwise
    /// `layer`, `None` where a channel's output stage or the residual term has no short path.
    #[inline(always)]
    fn of(layer: &crate::format::Layer<'_>, first: usize, n: usize) -> Option<Lanes> {
        let out = super::super::output::Out::of(layer);
        let mut lanes = Lanes {
            weights: [[0; LANES_MAX]; 9],
            stages: [[0; LANES_MAX]; 4],
            out: out.lanes()?,
            z_in: i32::from(layer.record.input_zero),
            first,
            channels: n.min(LANES_MAX),
        };
        let weights = layer.weight_bytes().get(9 * first..9 * (first + n))?;
        for (o, filter) in weights.chunks_exact(9).take(LANES_MAX).enumerate() {
            for (t, &w) in filter.iter().enumerate() {
                lanes.weights[t][o] = i32::from(w as i8);
            }
        }
        let mut channels = Params::of(layer).channels().skip(first);
        for o in 0..lanes.channels {
            let stage = out.stage(channels.next()?)?.lanes();
            for (k, v) in stage.into_iter().enumerate() {
                lanes.stages[k][o] = v;
            }
        }
        Some(lanes)
    }

    /// Channels `o .. o + G` of this pass (the layer's `first + o ..`) of one output pixel: the
    /// sum over `taps` of `w·(x − z_in)`, then §8's output stage into `dst[o..o + G]` (`dst`
    /// starts at the pass's first channel and holds the block input of a residual layer).
    #[inline(always)]
    fn group<const G: usize, const INSIDE: bool>(
        &self,
        rows: &[&[i8]; 3],
        taps: &[Tap],
        at: usize,
        c: usize,
        o: usize,
        dst: &mut [i8],
    ) -> Result<(), Error> {
        #[inline(always)]
        fn chunk<const G: usize>(s: &[i32], o: usize) -> Option<&[i32; G]> {
            s.get(o..).and_then(|s| s.first_chunk::<G>())
        }
        let mut acc = [0i32; G];
        let mut tap = |row: &[i8], at: usize, t: usize| -> Result<(), Error> {
            let x = row
                .get(at + self.first + o..)
                .and_then(|r| r.first_chunk::<G>())
                .ok_or(Error::KernelShape)?;
            let w = chunk::<G>(&self.weights[t], o).ok_or(Error::KernelShape)?;
            for l in 0..G {
                acc[l] += w[l] * (i32::from(x[l]) - self.z_in);
            }
            Ok(())
        };
        if INSIDE {
            for (ky, row) in rows.iter().enumerate() {
                for kx in 0..3 {
                    tap(row, at + kx * c, 3 * ky + kx)?;
                }
            }
        } else {
            for t in taps {
                tap(rows[t.row], t.at, t.t)?;
            }
        }
        let (Some(bias), Some(mult), Some(round), Some(shift)) = (
            chunk::<G>(&self.stages[0], o),
            chunk::<G>(&self.stages[1], o),
            chunk::<G>(&self.stages[2], o),
            chunk::<G>(&self.stages[3], o),
        ) else {
            return Err(Error::KernelShape);
        };
        let d = dst
            .get_mut(o..)
            .and_then(|d| d.first_chunk_mut::<G>())
            .ok_or(Error::KernelShape)?;
        let stage = |l: usize| Stage::from_lanes([bias[l], mult[l], round[l], shift[l]]);
        let lo = self.out.lo;
        match self.out.residual {
            None => {
                for l in 0..G {
                    d[l] = clamp_i8(stage(l).apply(acc[l]), lo);
                }
            }
            Some(residual) => {
                for l in 0..G {
                    let v = stage(l).apply(acc[l]).saturating_add(residual.term(d[l]));
                    d[l] = clamp_i8(v, lo);
                }
            }
        }
        Ok(())
    }
}

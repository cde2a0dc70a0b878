//! The one vector microkernel of the conv kernels, [`accumulate`]: the multiply-accumulate loop
//! nest over a register block's input strip, written once over the [`Lanes`] that each vector
//! kernel's token implements (one instruction set's load, broadcast and multiply-accumulate),
//! as RustFFT writes its AVX butterflies once over an `AvxVector` trait; and [`Blocked`], the
//! register-blocked conv that runs it for every block of pixels and channels and hands the
//! sums to the kernel's [`Store`]. Each kernel's `#[target_feature]` function calls
//! [`Blocked::run`] and inlines it all with its own instructions.
//!
//! `unsafe` here: the unchecked strip and weight loads, whose bounds [`accumulate`] checks once
//! before its loops.

use crate::error::{ensure, Error};
use crate::map::Rect;

use super::vector::{for_each_channel_block, run_blocks, Strip};
use super::Maps;

/// One instruction set's multiply-accumulate, as [`accumulate`] runs it. A kernel's token
/// implements it, so a value proves that the CPU has the features its methods use; each
/// method is `#[inline(always)]`, for the kernel's `#[target_feature]` function to inline.
pub(crate) trait Lanes: Copy {
    /// A strip element: an activation as the kernel stores it.
    type In: Copy + Default;
    /// A packed weight.
    type W: Copy;
    /// One input group, broadcast to every lane.
    type X: Copy;
    /// One weight vector: the weights of a vector of output channels for one input group.
    type Wv: Copy;
    /// The accumulators of a weight vector's channels.
    type Acc: Copy;
    /// Strip elements per input group (the channels one multiply takes per lane).
    const GROUP: usize;
    /// Weights per weight vector.
    const WIDTH: usize;
    /// Output channels per weight vector.
    const CHANNELS: usize;
    /// Zero accumulators.
    fn zero(self) -> Self::Acc;
    /// The input group at `p`, broadcast.
    ///
    /// # Safety
    /// `p` is valid for reads of [`Lanes::GROUP`] elements.
    unsafe fn input(self, p: *const Self::In) -> Self::X;
    /// The weight vector at `p`.
    ///
    /// # Safety
    /// `p` is valid for reads of [`Lanes::WIDTH`] elements.
    unsafe fn weights(self, p: *const Self::W) -> Self::Wv;
    /// `acc` plus each lane's products of the group, exactly (no lane saturates or wraps for
    /// the kernel's operand ranges).
    fn mac(self, acc: Self::Acc, x: Self::X, w: Self::Wv) -> Self::Acc;
}

/// [`Lanes`] for an x86-64 token whose vectors are `$v` (input groups, weight vectors and
/// accumulators alike): input groups of `$group` × `$in` (4 bytes, broadcast by `$set1` of the
/// i32), weight vectors of `$width` × `$w` (loaded by `$load`) for `$channels` output
/// channels, and `mac(acc, x, w) = $mac`.
#[cfg(target_arch = "x86_64")]
macro_rules! x86_lanes {
    (
        $(#[doc = $doc:expr])*
        $token:ty, $v:ty, ($in:ty, $group:literal), ($w:ty, $width:literal), $channels:literal,
        $zero:ident, $set1:ident, $load:ident, |$acc:ident, $x:ident, $wv:ident| $mac:expr
    ) => {
        $(#[doc = $doc])*
        impl Lanes for $token {
            type In = $in;
            type W = $w;
            type X = $v;
            type Wv = $v;
            type Acc = $v;
            const GROUP: usize = $group;
            const WIDTH: usize = $width;
            const CHANNELS: usize = $channels;
            // SAFETY (every intrinsic below): the token exists only where the CPU has the
            // features they need; `input` and `weights` read what their contract makes valid
            // (4 bytes unaligned, a vector unaligned).
            #[inline(always)]
            fn zero(self) -> $v {
                unsafe { $zero() }
            }
            #[inline(always)]
            unsafe fn input(self, p: *const $in) -> $v {
                unsafe { $set1(p.cast::<i32>().read_unaligned()) }
            }
            #[inline(always)]
            unsafe fn weights(self, p: *const $w) -> $v {
                unsafe { $load(p.cast()) }
            }
            #[inline(always)]
            fn mac(self, $acc: $v, $x: $v, $wv: $v) -> $v {
                unsafe { $mac }
            }
        }
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use x86_lanes;

/// How a kernel packs the weight vectors of a channel block: where [`accumulate`] finds
/// vector `v` of tap `t`, input group `g`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Order {
    /// Each vector's taps and groups in a run of their own: `(v·k² + t)·groups + g` vectors in.
    Blocked,
    /// Two vectors side by side per tap and group (AVX-VNNI's 16-channel blocks):
    /// `2·(t·groups + g) + v` vectors in.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Paired,
}

/// The one vector microkernel: `P` pixels × `NV` weight vectors of `Σ w·x` over a register
/// block's strip (`layout`: pixel `p` of tap `(ky, kx)` is strip pixel `ky·strip_w + p + kx`,
/// its input group `g` at element `GROUP·g`) and the packed weights of its channels (`order`).
/// Each weight vector loaded serves `P` pixels and each broadcast input `NV` vectors.
///
/// # Errors
/// [`Error::Internal`] if the strip or the weights are shorter than the geometry reads (never:
/// every kernel sizes both).
#[inline(always)]
pub(crate) fn accumulate<L: Lanes, const P: usize, const NV: usize>(
    lanes: L,
    strip: &[L::In],
    layout: &Strip<L::In>,
    packed: &[L::W],
    order: Order,
) -> Result<[[L::Acc; NV]; P], Error> {
    let (k, strip_w, stride) = (layout.k, layout.strip_w(), layout.stride);
    let (kk, groups) = (k * k, stride / L::GROUP);
    let (vector, group) = match order {
        Order::Blocked => (kk * groups * L::WIDTH, L::WIDTH),
        Order::Paired => (L::WIDTH, 2 * L::WIDTH),
    };
    // Bounds of the unchecked loads below, checked once: the last input group read ends at
    // element ((k − 1)·strip_w + P − 1 + k − 1)·stride + GROUP·groups ≤ k·strip_w·stride, the
    // last weight vector at `weights_end`.
    let weights_end = (NV.max(1) - 1) * vector + (kk * groups).max(1) * group - group + L::WIDTH;
    ensure(
        P + k - 1 <= strip_w && strip.len() >= k * strip_w * stride && packed.len() >= weights_end,
    )?;
    let mut acc = [[lanes.zero(); NV]; P];
    let (sp, wp) = (strip.as_ptr(), packed.as_ptr());
    for ky in 0..k {
        for kx in 0..k {
            let t = ky * k + kx;
            for g in 0..groups {
                // Not `array::from_fn`: its closure, compiled without the kernel's features,
                // is not always inlined, and then neither is the load in it.
                let at = (t * groups + g) * group;
                // SAFETY (both loads): v·vector + at + WIDTH ≤ weights_end ≤ packed.len()
                // since v < NV, t < k² and g < groups (checked above).
                let mut wv = [unsafe { lanes.weights(wp.add(at)) }; NV];
                for (v, w) in wv.iter_mut().enumerate().skip(1) {
                    *w = unsafe { lanes.weights(wp.add(v * vector + at)) };
                }
                for (p, a) in acc.iter_mut().enumerate() {
                    let at = (ky * strip_w + p + kx) * stride + L::GROUP * g;
                    // SAFETY: at + GROUP ≤ k·strip_w·stride ≤ strip.len() since p + kx <
                    // strip_w, ky < k and GROUP·groups ≤ stride (checked above).
                    let x = unsafe { lanes.input(sp.add(at)) };
                    for v in 0..NV {
                        a[v] = lanes.mac(a[v], x, wv[v]);
                    }
                }
            }
        }
    }
    Ok(acc)
}

/// How a kernel turns a register block's accumulators into output bytes (NUMERICS.md §8).
pub(crate) trait Store<L: Lanes> {
    /// Requantizes `P` pixels × `NV` vectors of accumulators of the channels from `c0` and
    /// stores the first `n` pixels' channels below C_out at `output[at(j) + c..]` (a residual
    /// layer's input is read there first).
    ///
    /// # Errors
    /// [`Error::Internal`] if a pixel's channels do not fit `output` (never: the caller checked
    /// the output frame).
    fn store<const P: usize, const NV: usize>(
        &self,
        lanes: L,
        acc: &[[L::Acc; NV]; P],
        c0: usize,
        n: usize,
        output: &mut [i8],
        at: impl Fn(usize) -> usize,
    ) -> Result<(), Error>;
}

/// A dense conv as a register-blocked vector kernel runs it.
pub(crate) struct Blocked<'a, L: Lanes, S> {
    /// The kernel's token.
    pub(crate) lanes: L,
    /// The strip of a register block: `layout.width` pixels of one output row, or their
    /// patches ([`Strip::patches`]) for a strided call.
    pub(crate) layout: Strip<L::In>,
    /// The packed weights: `k²·layout.stride` per output channel, from channel 0.
    pub(crate) packed: &'a [L::W],
    /// The weight vectors' order within a block of channels.
    pub(crate) order: Order,
    /// Output channels.
    pub(crate) cout: usize,
    /// The requantization.
    pub(crate) store: S,
}

impl<L: Lanes, S: Store<L>> Blocked<'_, L, S> {
    /// The conv over `region` ([`run_blocks`], the strip in `strip`, each activation as `to`
    /// makes it): for each register block of `P = layout.width` pixels (`Q` pixels'
    /// accumulators where it has at most `Q`) and each block of two weight vectors of output
    /// channels (one for the last), [`accumulate`] then [`Store::store`].
    #[inline(always)]
    pub(crate) fn run<const P: usize, const Q: usize>(
        &self,
        maps: Maps<'_, '_>,
        region: &Rect,
        strip: &mut [L::In],
        to: impl Fn(i8) -> L::In,
    ) -> Result<bool, Error> {
        let layout = &self.layout;
        let per_channel = layout.k * layout.k * layout.stride;
        let out_frame = maps.out_frame;
        run_blocks(maps, region, strip, layout, to, |strip, b, output| {
            let at = |j: usize| out_frame.index(b.x + j, b.y);
            for_each_channel_block(self.cout, L::CHANNELS, |c0, wide| {
                let wb = self.packed.get(c0 * per_channel..).unwrap_or(&[]);
                let n = b.n;
                match (wide, n > Q) {
                    (true, true) => self.block::<P, 2>(strip, wb, c0, n, output, at),
                    (true, false) => self.block::<Q, 2>(strip, wb, c0, n, output, at),
                    (false, true) => self.block::<P, 1>(strip, wb, c0, n, output, at),
                    (false, false) => self.block::<Q, 1>(strip, wb, c0, n, output, at),
                }
            })
        })
    }

    /// `P` pixels × `NV` weight vectors of channels from `c0` (`packed` from its first).
    #[inline(always)]
    fn block<const P: usize, const NV: usize>(
        &self,
        strip: &[L::In],
        packed: &[L::W],
        c0: usize,
        n: usize,
        output: &mut [i8],
        at: impl Fn(usize) -> usize,
    ) -> Result<(), Error> {
        let acc = accumulate::<L, P, NV>(self.lanes, strip, &self.layout, packed, self.order)?;
        self.store.store(self.lanes, &acc, c0, n, output, at)
    }
}

//! The one vector microkernel of the conv kernels, [`accumulate`]: the multiply-accumulate loop
//! nest over a register block's input strip, written once over the [`Lanes`] that each vector
//! kernel's token implements (one instruction set's load, broadcast and multiply-accumulate),
//! as RustFFT writes its AVX butterflies once over an `AvxVector` trait. Each kernel's
//! `#[target_feature]` block function calls it and inlines it with its own instructions.
//!
//! `unsafe` here: the unchecked strip and weight loads, whose bounds [`accumulate`] checks once
//! before its loops.

use crate::error::{ensure, Error};

use super::vector::Strip;

/// One instruction set's multiply-accumulate, as [`accumulate`] runs it. A kernel's token
/// implements it, so a value proves that the CPU has the features its methods use; each
/// method is `#[inline(always)]`, for the kernel's `#[target_feature]` function to inline.
pub(crate) trait Lanes: Copy {
    /// A strip element: an activation as the kernel stores it.
    type In: Copy;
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
                let wv: [L::Wv; NV] = core::array::from_fn(|v| {
                    // SAFETY: v·vector + (t·groups + g)·group + WIDTH ≤ weights_end ≤
                    // packed.len() since v < NV, t < k² and g < groups (checked above).
                    unsafe { lanes.weights(wp.add(v * vector + (t * groups + g) * group)) }
                });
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

//! What the vector kernels (`vnni.rs`, `avx2.rs`, `neon.rs`) share: the dispatch from
//! [`super::conv`], a layer's counts as they pack it, its prepared form (or one made for the
//! call), and the driver loop over register blocks with its input strip.
//!
//! The helpers are generic and `#[inline(always)]`: each kernel's `#[target_feature]` function
//! inlines them (and the closures it passes, which inherit its features), so the loops are
//! compiled with the kernel's instruction set as when every kernel wrote them out.

#![cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(dead_code)
)]

use crate::format::{Layer, LayerKind};
use crate::plan::Rect;

use super::{ConvKernel, ConvParams, Maps};

/// Runs `kernel`'s vector loop where it has one and takes the call (stride 1, the layer inside
/// its budgets) and returns `true`; otherwise returns `false` without writing anything, and
/// the caller runs a portable loop.
#[cfg_attr(
    not(any(target_arch = "x86_64", target_arch = "aarch64")),
    allow(unused_variables)
)]
pub(super) fn conv(
    kernel: ConvKernel,
    params: &ConvParams<'_, '_>,
    maps: Maps<'_, '_>,
    region: &Rect,
) -> bool {
    if params.stride != 1 {
        return false;
    }
    let (layer, prepared) = (params.layer, params.prepared);
    match kernel {
        #[cfg(target_arch = "x86_64")]
        ConvKernel::Vnni512(token) => super::vnni::conv(token, layer, prepared, maps, region),
        #[cfg(target_arch = "x86_64")]
        ConvKernel::Avx2(token) => super::avx2::conv(token, layer, prepared, maps, region),
        #[cfg(target_arch = "x86_64")]
        ConvKernel::AvxVnni(token) => super::avx2::conv_vnni(token, layer, prepared, maps, region),
        #[cfg(target_arch = "aarch64")]
        ConvKernel::Neon(token) => super::neon::conv(
            super::neon::Token::Neon(token),
            layer,
            prepared,
            maps,
            region,
        ),
        #[cfg(target_arch = "aarch64")]
        ConvKernel::Sdot(token) => super::neon::conv(
            super::neon::Token::Sdot(token),
            layer,
            prepared,
            maps,
            region,
        ),
        _ => false,
    }
}

/// A conv layer's counts as a vector kernel packs it. `C_in` is padded to the group of input
/// channels its multiply takes at once (a pair for `vpmaddwd`, 4 for `vpdpbusd` and `sdot`):
/// that is the only difference between the kernels' shapes; their budgets are their own.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PackShape {
    /// Kernel size, 3 or 1.
    pub(crate) k: usize,
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    /// `C_in` rounded up to whole groups of the kernel's `cin_multiple`.
    pub(crate) cin_padded: usize,
}

impl PackShape {
    /// The shape of a 3×3 or 1×1 layer with channels in and out; `None` for depthwise layers
    /// (no vector kernel runs them) and empty ones.
    pub(crate) fn of(layer: &Layer<'_>, cin_multiple: usize) -> Option<PackShape> {
        let rec = &layer.record;
        let k = match rec.kind {
            LayerKind::Conv3x3 => 3usize,
            LayerKind::Conv1x1 => 1,
            LayerKind::Depthwise3x3 => return None,
        };
        let cin = usize::from(rec.in_channels);
        let cout = usize::from(rec.out_channels);
        (cin > 0 && cout > 0).then_some(PackShape {
            k,
            cin,
            cout,
            cin_padded: cin.div_ceil(cin_multiple) * cin_multiple,
        })
    }
    /// `C_out` rounded up to whole blocks of `lanes` channels.
    pub(crate) fn cout_to(&self, lanes: usize) -> usize {
        self.cout.div_ceil(lanes) * lanes
    }
    /// Elements of the input strip of a register block of `block` pixels in one output row:
    /// `k` rows × `block + k − 1` pixels × the padded `C_in`.
    pub(crate) fn strip_len(&self, block: usize) -> usize {
        self.k * (block + self.k - 1) * self.cin_padded
    }
}

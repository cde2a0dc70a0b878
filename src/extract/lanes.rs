//! The run's stages outside the convs as [`LaneOp`]s, which the run hands to its kernel's
//! [`ConvKernel::lanes`](crate::conv::ConvKernel) so that a vector kernel compiles each for its
//! registers: fusion (§7), up-sampling (§3) and §12's normalisation.

use crate::conv::LaneOp;
use crate::error::Error;
use crate::fuse::{fuse, FuseInput};
use crate::map::{MapMut, MapRef, Rect};
use crate::numerics::normalize_descriptors;
use crate::ops::upsample;

/// NUMERICS.md §7's fusion of a tile, as the kernel's vector registers run it
/// ([`ConvKernel::lanes`](crate::conv::ConvKernel)).
pub(super) struct Fuse<'i, 's, 'a, 'r, 'd> {
    pub(super) input: &'i FuseInput<'s, 'a>,
    pub(super) tile: &'r Rect,
    pub(super) out: &'d mut [i8],
}

impl LaneOp for Fuse<'_, '_, '_, '_, '_> {
    type Out = Result<(), Error>;
    #[inline(always)]
    fn run(self) -> Result<(), Error> {
        fuse(self.input, self.tile, self.out)
    }
}

/// NUMERICS.md §3's up-sampling of one op's region, as the kernel's vector registers run it
/// ([`ConvKernel::lanes`](crate::conv::ConvKernel)).
pub(super) struct Upsample<'i, 'o, 'a, 'b, 'r, 'c> {
    pub(super) input: &'i MapRef<'a>,
    pub(super) output: &'o mut MapMut<'b>,
    pub(super) region: &'r Rect,
    pub(super) columns: &'c mut [i32],
}

impl LaneOp for Upsample<'_, '_, '_, '_, '_, '_> {
    type Out = Result<(), Error>;
    #[inline(always)]
    fn run(self) -> Result<(), Error> {
        upsample(self.input, self.output, self.region, self.columns)
    }
}

/// NUMERICS.md §12 on a tile's descriptors, as the kernel's vector registers run it
/// ([`ConvKernel::lanes`](crate::conv::ConvKernel)).
pub(super) struct Normalize<'d> {
    pub(super) descriptors: &'d mut [i8],
    pub(super) channels: usize,
    pub(super) exact: bool,
}

impl LaneOp for Normalize<'_> {
    type Out = ();
    #[inline(always)]
    fn run(self) {
        normalize_descriptors(self.descriptors, self.channels, self.exact);
    }
}

//! The kernel layer's one abstraction: the [`Kernel`] trait (a name, a detection token, a
//! prepared size, a preparation and a run) and the one list of kernels, [`ConvKernel`], from
//! which detection ([`ConvKernel::detect`], [`ConvKernel::available`]), names, dispatch and
//! preparation ([`crate::prepare`]) all come.
//!
//! Adding a kernel is one new file (its module, whose token type implements [`Kernel`]) and one
//! entry in the list at the bottom of this file; nothing else names kernels. (TFLite Micro
//! registers an op once, Init / Prepare / Eval; tract-linalg describes a kernel once.)

use crate::error::Error;
use crate::format::Layer;
use crate::map::Rect;

use super::{ConvDims, ConvParams, Maps};

/// One conv kernel, described once. The implementing type is the kernel's token: a value
/// exists only where the CPU runs the kernel (only [`Kernel::detect`] makes one), which is what
/// makes its `#[target_feature]` functions sound to call.
pub(crate) trait Kernel: Copy + Into<ConvKernel> {
    /// The kernel's name, as [`ConvKernel::by_name`] takes it.
    const NAME: &'static str;
    /// Whether [`ConvKernel::detect`] picks the kernel where it is found (`false`: only
    /// [`ConvKernel::available`] lists it, for tests and forcing it by name).
    const PREFERRED: bool = true;
    /// Whether [`Kernel::run`] takes strided calls (the vector kernels whose register block
    /// reads a strip through `mac::Blocked` (x86_64 and AArch64 only), which then gathers each pixel's patch);
    /// `false`: they run the portable loop.
    const STRIDED: bool = false;
    /// Whether depthwise layers run pixel-major (`depthwise::by_lanes`, one pixel's channels
    /// in vector groups) through [`Kernel::lanes`]: the vector kernels. `false`: the
    /// channel-outer loop of `conv/depthwise.rs` (the portable kernels, the Cortex-M asm).
    const PIXEL_MAJOR_DEPTHWISE: bool = false;
    /// The token, where this CPU runs the kernel.
    fn detect() -> Option<Self>;
    /// Words of the form [`Kernel::prepare`] writes for `layer`, `None` where the kernel
    /// prepares nothing for it (it then runs the layer from the blob, or does not take it).
    fn prepared_words(layer: &Layer<'_>) -> Option<usize> {
        let _ = layer;
        None
    }
    /// Writes `layer`'s form into `dst` (exactly [`Kernel::prepared_words`] long); `false`
    /// where the kernel prepares nothing for it.
    fn prepare(layer: &Layer<'_>, dst: &mut [i64]) -> bool {
        let _ = (layer, dst);
        false
    }
    /// Words of the form a [`Kernel::run`] without a prepared one would make for `layer` at
    /// `stride` on every call (the vector kernels': within their per-call budgets, and only
    /// for the strides they take), `None` where it makes none. An unprepared run
    /// ([`crate::extract()`]) packs it into its scratch first ([`crate::prepare::packing_len`])
    /// and passes it as prepared: the same form, off the stack.
    fn per_call_words(layer: &Layer<'_>, stride: usize) -> Option<usize> {
        let _ = (layer, stride);
        None
    }
    /// Runs the conv of `call` over `region` and returns `true`, or returns `false` without
    /// writing anything for a call the kernel does not take (a stride, a layer beyond its
    /// budgets): [`super::conv`] then runs the portable loop.
    ///
    /// # Errors
    /// [`Error::Internal`] where a bound the kernel's own sizing guarantees fails (a bug).
    fn run(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error>;

    /// Runs `op` compiled for the kernel's vector registers (the vector kernels: a
    /// `#[target_feature]` function of their features that `op` is inlined into), or as the
    /// build compiled it (the portable kernels): how the ops outside the convs get the vector
    /// code the CPU runs from one portable loop, in a default build.
    fn lanes<Op: LaneOp>(self, op: Op) -> Op::Out {
        op.run()
    }
}

/// A loop that [`Kernel::lanes`] compiles for a kernel's vector registers: its `run` and
/// whatever that calls are `#[inline(always)]`, so that all of it is compiled inside the
/// kernel's `#[target_feature]` function (a call out of it runs the build's baseline code).
pub(crate) trait LaneOp {
    /// What it returns.
    type Out;
    /// The loop.
    fn run(self) -> Self::Out;
}

/// One dense conv call as a kernel receives it: shapes checked by [`super::conv`] (the maps'
/// channels are the layer's, the buffers hold their frames, the frames hold `region` and the
/// input it reads), the layer not depthwise, `k·k·C_in` within the portable patch buffer.
pub(crate) struct Call<'a, 'b> {
    /// The layer, its stride and its prepared form.
    pub(crate) params: &'a ConvParams<'a, 'a>,
    /// The map sizes and the stride.
    pub(crate) dims: &'a ConvDims,
    /// The input and output maps.
    pub(crate) maps: Maps<'a, 'b>,
    /// The caller's working arrays, for the kernels that keep theirs between calls.
    pub(crate) buffers: Option<&'b mut super::pairs::Buffers>,
}

/// A function of a kernel, run by [`ConvKernel::visit`] on the kernel a [`ConvKernel`] holds
/// (Rust has no generic closures).
pub(crate) trait Visit {
    /// What it returns.
    type Out;
    /// Runs on `kernel`.
    fn visit<K: Kernel>(self, kernel: K) -> Self::Out;
}

/// Declares [`ConvKernel`] from the list: one variant per kernel, the vector kernels (tokens
/// made by run-time detection) in the order [`ConvKernel::detect`] prefers them, then the
/// portable ones (unit variants). Generates the token conversions, detection, the listing and
/// the one dispatch, [`ConvKernel::visit`].
macro_rules! kernels {
    (
        $(#[doc = $doc:expr])*
        pub enum $name:ident {
            vector {
                $(
                    $(#[doc = $vdoc:expr])*
                    #[cfg($vcfg:meta)]
                    $vector:ident($token:ty),
                )*
            }
            portable {
                $(
                    $(#[doc = $pdoc:expr])*
                    $portable:ident = $unit:path,
                )*
            }
        }
    ) => {
        $(#[doc = $doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub enum $name {
            $(
                $(#[doc = $vdoc])*
                #[cfg($vcfg)]
                $vector($token),
            )*
            $(
                $(#[doc = $pdoc])*
                $portable,
            )*
        }

        $(
            #[cfg($vcfg)]
            impl From<$token> for $name {
                fn from(token: $token) -> Self {
                    $name::$vector(token)
                }
            }
        )*
        $(
            impl From<$unit> for $name {
                fn from(_: $unit) -> Self {
                    $name::$portable
                }
            }
        )*

        impl $name {
            /// Runs `visitor` on the kernel this value holds: the one dispatch from a
            /// [`ConvKernel`] to its [`Kernel`].
            pub(crate) fn visit<V: Visit>(self, visitor: V) -> V::Out {
                match self {
                    $(
                        #[cfg($vcfg)]
                        $name::$vector(token) => visitor.visit(token),
                    )*
                    $(
                        $name::$portable => visitor.visit($unit),
                    )*
                }
            }

            /// The first kernel of the list that this CPU runs and that is preferred where
            /// found.
            fn first_preferred() -> Option<$name> {
                $(
                    #[cfg($vcfg)]
                    if <$token as Kernel>::PREFERRED {
                        if let Some(token) = <$token as Kernel>::detect() {
                            return Some(token.into());
                        }
                    }
                )*
                $(
                    if <$unit as Kernel>::PREFERRED {
                        if let Some(token) = <$unit as Kernel>::detect() {
                            return Some(token.into());
                        }
                    }
                )*
                None
            }

            /// Every kernel of the list this CPU runs, in the list's order.
            fn all_detected() -> heapless::Vec<$name, 6> {
                let mut all = heapless::Vec::new();
                $(
                    #[cfg($vcfg)]
                    if let Some(token) = <$token as Kernel>::detect() {
                        let _ = all.push(token.into());
                    }
                )*
                $(
                    if let Some(token) = <$unit as Kernel>::detect() {
                        let _ = all.push(token.into());
                    }
                )*
                all
            }
        }
    };
}

kernels! {
    /// The inner loop of [`super::conv`]. All give exactly the same integers; they differ only
    /// in what the compiler makes of them.
    pub enum ConvKernel {
        vector {
            /// AArch64 dotprod (`conv/neon.rs`, `sdot`, 4 × i8 per lane): raw i8 activations
            /// with the exact correction `z_in·Σw` prepared once per model, otherwise as
            /// [`ConvKernel::Neon`]. Only [`super::Sdot::detect`] makes the token (run time on
            /// Linux/Android, else the build's target features).
            #[cfg(target_arch = "aarch64")]
            Sdot(super::Sdot),
            /// AArch64 NEON (`conv/neon.rs`, `smlal` on i16, the AArch64 baseline):
            /// activations as `x − z_in` in i16, weights widened once per model by
            /// [`crate::prepare`], 4 pixels × 16 output channels of register accumulators,
            /// scalar [`crate::numerics`] requantization. Strided convs and 3×3 layers with
            /// more than 64 channels in or out run [`ConvKernel::Block8`]'s loop, depthwise
            /// layers the pixel-major one (`depthwise::by_lanes`), both on NEON registers
            /// (`Kernel::lanes`).
            #[cfg(target_arch = "aarch64")]
            Neon(super::Neon),
            /// x86-64 AVX-512 VNNI (`vpdpbusd`, u8 × i8 in groups of 4): activations offset to
            /// u8 with an exact per-channel correction, weights packed once per model by
            /// [`crate::prepare`] (or per call without it), 8 pixels × 32 output channels of
            /// register accumulators, vectorised requantization. Only
            /// [`super::Avx512Vnni::detect`] makes the token, so this variant exists only on
            /// CPUs that have the features. Strided convs read each output pixel's patch as a
            /// 1×1 conv over `k²·C_in` inputs, on the same packed weights
            /// (`Strip::patches` in `conv/vector.rs`). Layers beyond its budgets (3×3 with more
            /// than 128 channels in or out prepared, 64 unprepared) run [`ConvKernel::Block8`]'s
            /// loop, depthwise layers the pixel-major one (`depthwise::by_lanes`), both
            /// compiled for AVX-512 (`Kernel::lanes`).
            #[cfg(target_arch = "x86_64")]
            Vnni512(super::Avx512Vnni),
            /// x86-64 AVX-VNNI (`conv/avx2.rs`, `vpdpbusd` on ymm: Alder Lake and later client
            /// CPUs, which lack AVX-512): the AVX-512 VNNI kernel's arithmetic (u8-offset
            /// activations, exact `(z_in + 128)·Σw` correction, weights packed once per model
            /// in its layout) on 256-bit vectors, 6 pixels × 16 output channels, the AVX2
            /// kernel's requantization. Only [`super::AvxVnni::detect`] makes the token.
            /// Strided convs read patches, as [`ConvKernel::Vnni512`]'s. Layers beyond its
            /// budgets (3×3 with more than 64 channels in or out) run [`ConvKernel::Block8`]'s
            /// loop, depthwise layers the pixel-major one, both compiled for AVX2
            /// (`Kernel::lanes`).
            #[cfg(target_arch = "x86_64")]
            AvxVnni(super::AvxVnni),
            /// x86-64 AVX2 (`conv/avx2.rs`, `vpmaddwd`, i16 × i16 in pairs): activations stored
            /// as `x − z_in` in i16, weights widened to i16 and packed in input-channel pairs
            /// once per model by [`crate::prepare`] (or per call without it), 6 pixels × 16
            /// output channels of register accumulators, vectorised requantization where
            /// per-layer bounds show it cannot saturate (scalar [`crate::numerics`] otherwise).
            /// Only [`super::Avx2::detect`] makes the token. Layers beyond its budgets (3×3
            /// with more than 64 channels in or out) and strided convs (its 3×3 form is
            /// Winograd's, whose tiles need stride 1) run [`ConvKernel::Block8`]'s loop,
            /// depthwise layers the pixel-major one, both compiled for AVX2
            /// (`Kernel::lanes`).
            #[cfg(target_arch = "x86_64")]
            Avx2(super::Avx2),
        }
        portable {
            /// The Cortex-M kernel (`conv/pairs.rs`): 2 output channels × 2 pixels per inner
            /// loop over 64-bit words of four i16 taps, each loaded register feeding two
            /// multiply-accumulates (one SMLAD per word half on Cortex-M4/M7), filters packed
            /// once per model by [`crate::prepare`] (or per block without it). Depthwise
            /// layers run their own loop. Detected everywhere, preferred on 32-bit Arm.
            Pairs = super::pairs::Pairs,
            /// Up to 8 pixels per widened filter, one reduction per pixel over single taps
            /// (`conv/block8.rs`): LLVM's loop vectorizer turns it into `pmaddwd` on x86 (SSE2
            /// and up). Runs everywhere, and runs what the other kernels do not take.
            Block8 = super::block8::Block8,
        }
    }
}

impl ConvKernel {
    /// The fastest kernel this CPU runs, chosen at run time: on x86-64 `Vnni512` where cpuid
    /// reports AVX-512 VNNI (and the OS saves its registers), else `AvxVnni` where it reports
    /// AVX-VNNI, else `Avx2` where it reports AVX2; on AArch64 `Sdot` where the CPU has the
    /// dotprod extension, else `Neon`; [`ConvKernel::Pairs`] on 32-bit Arm;
    /// [`ConvKernel::Block8`] elsewhere.
    pub fn detect() -> ConvKernel {
        ConvKernel::first_preferred().unwrap_or(ConvKernel::Block8)
    }

    /// Every kernel this CPU can run (tests compare them all), the vector kernels first in
    /// the order [`ConvKernel::detect`] prefers them.
    pub fn available() -> heapless::Vec<ConvKernel, 6> {
        ConvKernel::all_detected()
    }

    /// The kernel named `name` (`block8`, `pairs`; `vnni512`, `avxvnni`, `avx2` on x86-64;
    /// `neon`, `sdot` on AArch64), if this CPU runs it: for forcing a kernel from a command
    /// line or an environment variable.
    pub fn by_name(name: &str) -> Option<ConvKernel> {
        ConvKernel::available()
            .into_iter()
            .find(|k| k.name() == name)
    }

    /// The kernel's name, as [`ConvKernel::by_name`] takes it.
    pub fn name(&self) -> &'static str {
        struct Name;
        impl Visit for Name {
            type Out = &'static str;
            fn visit<K: Kernel>(self, _: K) -> &'static str {
                K::NAME
            }
        }
        self.visit(Name)
    }

    /// Words of `layer`'s prepared form for this kernel (0 where it prepares nothing).
    pub(crate) fn prepared_words(self, layer: &Layer<'_>) -> usize {
        struct Words<'r, 'l>(&'r Layer<'l>);
        impl Visit for Words<'_, '_> {
            type Out = usize;
            fn visit<K: Kernel>(self, _: K) -> usize {
                K::prepared_words(self.0).unwrap_or(0)
            }
        }
        self.visit(Words(layer))
    }

    /// [`Kernel::per_call_words`] of this kernel (0 where it packs nothing per call).
    pub(crate) fn per_call_words(self, layer: &Layer<'_>, stride: usize) -> usize {
        struct Words<'r, 'l>(&'r Layer<'l>, usize);
        impl Visit for Words<'_, '_> {
            type Out = usize;
            fn visit<K: Kernel>(self, _: K) -> usize {
                K::per_call_words(self.0, self.1).unwrap_or(0)
            }
        }
        self.visit(Words(layer, stride))
    }

    /// Writes `layer`'s prepared form for this kernel into `dst` (exactly
    /// [`ConvKernel::prepared_words`] long); `false` where it prepares nothing.
    pub(crate) fn prepare(self, layer: &Layer<'_>, dst: &mut [i64]) -> bool {
        struct Prepare<'r, 'l, 'd>(&'r Layer<'l>, &'d mut [i64]);
        impl Visit for Prepare<'_, '_, '_> {
            type Out = bool;
            fn visit<K: Kernel>(self, _: K) -> bool {
                K::prepare(self.0, self.1)
            }
        }
        self.visit(Prepare(layer, dst))
    }

    /// Runs this kernel on `call` (see [`Kernel::run`]).
    pub(crate) fn run(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
        struct Run<'a, 'b, 'r>(Call<'a, 'b>, &'r Rect);
        impl Visit for Run<'_, '_, '_> {
            type Out = Result<bool, Error>;
            fn visit<K: Kernel>(self, kernel: K) -> Result<bool, Error> {
                kernel.run(self.0, self.1)
            }
        }
        self.visit(Run(call, region))
    }

    /// Runs `op` compiled for this kernel's vector registers (see [`Kernel::lanes`]).
    pub(crate) fn lanes<Op: LaneOp>(self, op: Op) -> Op::Out {
        struct Lanes<Op>(Op);
        impl<Op: LaneOp> Visit for Lanes<Op> {
            type Out = Op::Out;
            fn visit<K: Kernel>(self, kernel: K) -> Op::Out {
                kernel.lanes(self.0)
            }
        }
        self.visit(Lanes(op))
    }

    /// Runs the depthwise conv of `call` over `region` pixel-major on this kernel's registers
    /// and returns `true`, or returns `false` without writing anything where the kernel keeps
    /// the channel-outer loop ([`Kernel::PIXEL_MAJOR_DEPTHWISE`]).
    ///
    /// # Errors
    /// As [`Kernel::run`].
    pub(crate) fn depthwise(self, call: Call<'_, '_>, region: &Rect) -> Result<bool, Error> {
        struct PixelMajor;
        impl Visit for PixelMajor {
            type Out = bool;
            fn visit<K: Kernel>(self, _: K) -> bool {
                K::PIXEL_MAJOR_DEPTHWISE
            }
        }
        // The pixel-major loop exists where vector kernels do.
        #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
        if self.visit(PixelMajor) {
            return self.lanes(super::depthwise::ByLanes(call, region));
        }
        let _ = (call, region, PixelMajor);
        Ok(false)
    }
}

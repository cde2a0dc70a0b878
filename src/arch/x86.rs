//! x86-64 feature detection for the vector conv kernels: cpuid leaves 1 and 7 and XCR0 (the
//! state components the OS saves), read in one place, each kernel's token asking for what it
//! needs ([`Features::avx2`], [`Features::avx_vnni`], [`Features::avx512_vnni`]).

use core::arch::x86_64::{__cpuid, __cpuid_count, _xgetbv, CpuidResult};

/// What cpuid and XCR0 report, as the kernels' detection reads it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Features {
    leaf1: CpuidResult,
    leaf7: CpuidResult,
    /// Leaf 7 sub-leaf 1's `eax`, 0 where sub-leaf 0 does not report it.
    leaf7_1_eax: u32,
    xcr0: u64,
}

impl Features {
    /// The CPU's report, `None` where cpuid has no leaf 7 or the OS does not enable XSAVE
    /// (OSXSAVE clear): no vector kernel runs then. A few cpuid instructions (slow under a
    /// hypervisor): callers detect once per run.
    pub(crate) fn read() -> Option<Features> {
        // SAFETY: cpuid exists on every x86-64 CPU; leaf 7 is read only when leaf 0 reports
        // it, and its sub-leaf 1 only when sub-leaf 0 does.
        #[allow(unused_unsafe)]
        let (max_leaf, leaf1, leaf7, leaf7_1_eax) = unsafe {
            let max = __cpuid(0).eax;
            let (l7, l7_1) = if max >= 7 {
                let l7 = __cpuid_count(7, 0);
                (
                    l7,
                    if l7.eax >= 1 {
                        __cpuid_count(7, 1).eax
                    } else {
                        0
                    },
                )
            } else {
                (__cpuid(0), 0)
            };
            (max, __cpuid(1), l7, l7_1)
        };
        let osxsave = leaf1.ecx & (1 << 27) != 0;
        if max_leaf < 7 || !osxsave {
            return None;
        }
        // SAFETY: OSXSAVE (checked above) means xgetbv is available and enabled.
        let xcr0 = unsafe { xcr0() };
        Some(Features {
            leaf1,
            leaf7,
            leaf7_1_eax,
            xcr0,
        })
    }

    /// AVX and AVX2, with the OS saving the SSE (XCR0 bit 1) and AVX (bit 2) state.
    pub(crate) fn avx2(&self) -> bool {
        let avx = self.leaf1.ecx & (1 << 28) != 0;
        let avx2 = self.leaf7.ebx & (1 << 5) != 0;
        avx && avx2 && self.xcr0 & 0x6 == 0x6
    }

    /// [`Features::avx2`] and AVX-VNNI (`vpdpbusd` on ymm, VEX-encoded).
    pub(crate) fn avx_vnni(&self) -> bool {
        self.avx2() && self.leaf7_1_eax & (1 << 4) != 0
    }

    /// AVX-512 F, BW and VNNI, with the OS saving the SSE (XCR0 bit 1), AVX (2), opmask (5),
    /// ZMM_Hi256 (6) and Hi16_ZMM (7) state.
    pub(crate) fn avx512_vnni(&self) -> bool {
        let f = self.leaf7.ebx & (1 << 16) != 0;
        let bw = self.leaf7.ebx & (1 << 30) != 0;
        let vnni = self.leaf7.ecx & (1 << 11) != 0;
        f && bw && vnni && self.xcr0 & 0xE6 == 0xE6
    }
}

/// A vector kernel's token `$token`: a proof, made only by its `detect`, that the CPU has the
/// features (and the OS saves the state) that [`Features`]'s `$has` tests.
macro_rules! x86_token {
    (
        $(#[doc = $doc:expr])*
        pub struct $token:ident;
        $(#[doc = $detect_doc:expr])*
        detect: $has:ident
    ) => {
        $(#[doc = $doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub struct $token(());

        impl $token {
            $(#[doc = $detect_doc])*
            pub fn detect() -> Option<Self> {
                crate::arch::x86::Features::read()?.$has().then_some($token(()))
            }
        }
    };
}
pub(crate) use x86_token;

/// XCR0, the state components the OS saves.
///
/// # Safety
/// The CPU must report OSXSAVE (cpuid leaf 1, ecx bit 27).
#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    _xgetbv(0)
}

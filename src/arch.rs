//! What is specific to one instruction set outside the conv kernels: the frame and loops of the
//! Armv7E-M `asm!` blocks shared by several modules, the M-profile loop hint, and x86-64
//! feature detection (`x86`: cpuid and XCR0, read in one place for every x86 kernel).

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
pub(crate) mod x86;

/// `body(count)` for the first `count = ⌊n/group⌋` groups of `n` values, if any; returns the
/// `group·count` values done, for the portable loop to finish the rest. The frame every
/// Armv7E-M asm loop that takes `group` values a pass shares (its count register must not
/// start at 0).
#[cfg(autoscaler_smlad)]
#[inline(always)]
pub(crate) fn in_groups(n: usize, group: usize, body: impl FnOnce(usize)) -> usize {
    let count = n / group;
    if count > 0 {
        body(count);
    }
    group * count
}

/// An Armv7E-M `asm!` block from its template lines and its operands by role, in the order
/// given (the order is the register allocator's, so it stays as each block was tuned):
/// `advance [p = start, …]` pointers the block moves past what it reads or writes (their ends
/// discarded), `update [p = start => end, …]` those whose end the caller keeps,
/// `keep [s = value, …]` registers read and written back into `value`, `read [k = value, …]`
/// inputs, `count value` the count register `{n}` (a [`counted_loop`]'s), `scratch [x, …]`
/// temporaries, `clobber ["r0", …]` named registers the block overwrites, then `options(…)`.
///
/// Why a macro: `asm!` operands cannot be passed to a function, and written out per block these
/// roles were most of each block's lines.
#[cfg(autoscaler_smlad)]
macro_rules! thumb_asm {
    (@operands [$($done:tt)*] options($($option:ident),*) $(,)?) => {
        core::arch::asm!($($done)* options($($option),*))
    };
    (@operands [$($done:tt)*] count $count:expr, $($rest:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($done)* n = inout(reg) $count => _,] $($rest)*)
    };
    (@operands [$($done:tt)*] advance [$($name:ident = $start:expr),* $(,)?], $($rest:tt)*) => {
        $crate::arch::thumb_asm!(
            @operands [$($done)* $($name = inout(reg) $start => _,)*] $($rest)*
        )
    };
    (
        @operands [$($done:tt)*]
        update [$($name:ident = $start:expr => $end:tt),* $(,)?], $($rest:tt)*
    ) => {
        $crate::arch::thumb_asm!(
            @operands [$($done)* $($name = inout(reg) $start => $end,)*] $($rest)*
        )
    };
    (@operands [$($done:tt)*] keep [$($name:ident = $value:expr),* $(,)?], $($rest:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($done)* $($name = inout(reg) $value,)*] $($rest)*)
    };
    (@operands [$($done:tt)*] read [$($name:ident = $value:expr),* $(,)?], $($rest:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($done)* $($name = in(reg) $value,)*] $($rest)*)
    };
    (@operands [$($done:tt)*] scratch [$($name:ident),* $(,)?], $($rest:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($done)* $($name = out(reg) _,)*] $($rest)*)
    };
    (@operands [$($done:tt)*] clobber [$($register:tt),* $(,)?], $($rest:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($done)* $(out($register) _,)*] $($rest)*)
    };
    ([$($line:expr),* $(,)?], $($operands:tt)*) => {
        $crate::arch::thumb_asm!(@operands [$($line,)*] $($operands)*)
    };
}
#[cfg(autoscaler_smlad)]
pub(crate) use thumb_asm;

/// A [`thumb_asm`] loop: the template lines run `count` times, counted down in `{n}` (SUBS, so
/// the block clobbers the flags). `count` must not be 0 (it would wrap): the caller's check, or
/// [`in_groups`]'s.
#[cfg(autoscaler_smlad)]
macro_rules! counted_loop {
    ([$($line:expr),* $(,)?], $($operands:tt)*) => {
        $crate::arch::thumb_asm!(
            ["2:", $($line,)* "subs {n}, {n}, #1", "bne 2b"],
            $($operands)*
        )
    };
}
#[cfg(autoscaler_smlad)]
pub(crate) use counted_loop;

/// `dst.copy_from_slice(src)` for the slices' common length: rows of maps between buffers (a
/// residual conv's input into its output, F into the fusion's buffer).
///
/// Why not `copy_from_slice` on Armv7E-M: it calls compiler-builtins' `memcpy`, one word a
/// pass, about 2 instructions a byte for these rows (2 % of the MCU model on the M7); word-
/// aligned rows take LDM/STM of 16 bytes in 4 instructions here, others two unaligned LDR/STR
/// pairs a pass (the cores allow unaligned single-word access, not LDM/LDRD).
#[inline(always)]
pub(crate) fn copy_bytes(dst: &mut [i8], src: &[i8]) {
    let n = dst.len().min(src.len());
    #[cfg(autoscaler_smlad)]
    #[allow(unsafe_code)]
    let done = {
        let (d, s) = (dst.as_mut_ptr(), src.as_ptr());
        if (d as usize | s as usize) & 3 == 0 {
            in_groups(n, 16, |blocks| {
                // SAFETY: reads `16·blocks ≤ n` bytes from `s` and writes as many at `d`, both
                // word-aligned (tested above) and inside their slices; the slices do not
                // overlap (one is borrowed mutably); pointers and count are the asm's own
                // registers, r2–r5 its data; no stack; flags clobbered (SUBS).
                unsafe {
                    counted_loop!(
                        ["ldm {s}!, {{r2, r3, r4, r5}}", "stm {d}!, {{r2, r3, r4, r5}}"],
                        advance [s = s, d = d],
                        count blocks,
                        clobber ["r2", "r3", "r4", "r5"],
                        options(nostack),
                    );
                }
            })
        } else {
            in_groups(n, 8, |pairs| {
                // SAFETY: as above for `8·pairs ≤ n` bytes, a word at a time (unaligned LDR
                // and STR are allowed on M-profile cores).
                unsafe {
                    counted_loop!(
                        [
                            "ldr {a}, [{s}], #4",
                            "ldr {b}, [{s}], #4",
                            "str {a}, [{d}], #4",
                            "str {b}, [{d}], #4",
                        ],
                        advance [s = s, d = d],
                        count pairs,
                        scratch [a, b],
                        options(nostack),
                    );
                }
            })
        }
    };
    #[cfg(not(autoscaler_smlad))]
    let done = 0;
    if let (Some(d), Some(s)) = (dst.get_mut(done..n), src.get(done..n)) {
        d.copy_from_slice(s);
    }
}

/// Placed in a loop body, keeps the loop rolled on M-profile Arm cores, and does nothing
/// elsewhere.
///
/// Why: LLVM's Arm backend runtime-unrolls small call-free loops by 4 on M-class cores. For the
/// channel loops of up-sampling and fusion, whose bodies already keep 6–10 pointers and
/// constants live, the unrolled copies do not fit the 13 registers and reload pointers and
/// weights from the stack; rolled, up-sampling's loop is 17 instructions a value (measured under
/// qemu, `tests/firmware`), a few percent under the unrolled one. The backend leaves a loop that
/// contains an inline-asm statement rolled; this one is empty, reads and writes nothing, and
/// keeps the flags.
#[inline(always)]
pub(crate) fn keep_rolled() {
    #[cfg(autoscaler_mclass)]
    #[allow(unsafe_code)]
    // SAFETY: an empty asm statement: no instructions, no registers, no memory, no flags.
    unsafe {
        core::arch::asm!("", options(nomem, nostack, preserves_flags));
    }
}

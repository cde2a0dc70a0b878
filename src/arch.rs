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
                    core::arch::asm!(
                        "2:",
                        "ldm {s}!, {{r2, r3, r4, r5}}",
                        "stm {d}!, {{r2, r3, r4, r5}}",
                        "subs {n}, {n}, #1",
                        "bne 2b",
                        s = inout(reg) s => _,
                        d = inout(reg) d => _,
                        n = inout(reg) blocks => _,
                        out("r2") _,
                        out("r3") _,
                        out("r4") _,
                        out("r5") _,
                        options(nostack),
                    );
                }
            })
        } else {
            in_groups(n, 8, |pairs| {
                // SAFETY: as above for `8·pairs ≤ n` bytes, a word at a time (unaligned LDR
                // and STR are allowed on M-profile cores).
                unsafe {
                    core::arch::asm!(
                        "2:",
                        "ldr {a}, [{s}], #4",
                        "ldr {b}, [{s}], #4",
                        "str {a}, [{d}], #4",
                        "str {b}, [{d}], #4",
                        "subs {n}, {n}, #1",
                        "bne 2b",
                        s = inout(reg) s => _,
                        d = inout(reg) d => _,
                        n = inout(reg) pairs => _,
                        a = out(reg) _,
                        b = out(reg) _,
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

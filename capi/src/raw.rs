//! The pointer checks: every raw pointer a C caller passes becomes a reference or a slice here,
//! after the checks that a C caller can get wrong (null, misaligned, a length whose bytes
//! exceed `isize::MAX`), and nowhere else. What cannot be checked (that the memory is really
//! there, initialised and not aliased) is each extern function's `# Safety` contract.
#![allow(unsafe_code)]

use core::ffi::c_void;
use core::mem::size_of;

use crate::status::Status;
use crate::types::{AutoscalerTile, AutoscalerTileFn};

/// Checks `p` (non-null, aligned for `T`) and a length of `len` elements.
fn check<T>(p: *const T, len: usize) -> Result<(), Status> {
    if p.is_null() {
        return Err(Status::NullPointer);
    }
    if !p.is_aligned() {
        return Err(Status::Misaligned);
    }
    match len.checked_mul(size_of::<T>()) {
        Some(bytes) if bytes <= isize::MAX as usize => Ok(()),
        _ => Err(Status::Overflow),
    }
}

/// `len` elements at `p`, shared.
///
/// # Safety
/// Where `p` is non-null and aligned, it points to `len` initialised elements that stay valid
/// and unmodified for `'a`.
pub(crate) unsafe fn slice<'a, T>(p: *const T, len: usize) -> Result<&'a [T], Status> {
    check(p, len)?;
    // SAFETY: non-null, aligned and of a representable size (checked); the rest is the caller's.
    Ok(unsafe { core::slice::from_raw_parts(p, len) })
}

/// `len` elements at `p`, exclusive.
///
/// # Safety
/// Where `p` is non-null and aligned, it points to `len` writable elements, valid for `'a`,
/// that nothing else reads or writes during `'a`.
pub(crate) unsafe fn slice_mut<'a, T>(p: *mut T, len: usize) -> Result<&'a mut [T], Status> {
    check(p, len)?;
    // SAFETY: as for `slice`, with exclusive access the caller's.
    Ok(unsafe { core::slice::from_raw_parts_mut(p, len) })
}

/// The object at `p`, shared.
///
/// # Safety
/// Where `p` is non-null and aligned, it points to a valid `T` that stays unmodified for `'a`.
pub(crate) unsafe fn get<'a, T>(p: *const T) -> Result<&'a T, Status> {
    check(p, 1)?;
    // SAFETY: non-null and aligned (checked); validity is the caller's.
    Ok(unsafe { &*p })
}

/// The object at `p`, exclusive.
///
/// # Safety
/// Where `p` is non-null and aligned, it points to writable memory of a `T` (every bit pattern
/// of the opaque handles and plain structs this crate writes is valid) that nothing else
/// reads or writes during `'a`.
pub(crate) unsafe fn get_mut<'a, T>(p: *mut T) -> Result<&'a mut T, Status> {
    check(p, 1)?;
    // SAFETY: non-null and aligned (checked); exclusivity is the caller's.
    Ok(unsafe { &mut *p })
}

/// Calls the caller's tile callback; `Err(code)` when it returns non-zero.
///
/// # Safety
/// `f` is a function that may be called with `user` and a tile valid for the call's duration.
pub(crate) unsafe fn call_sink(
    f: AutoscalerTileFn,
    user: *mut c_void,
    tile: &AutoscalerTile,
) -> Result<(), i32> {
    let Some(f) = f else {
        return Err(Status::NullPointer as i32);
    };
    // SAFETY: the caller's contract for `f` and `user`; `tile` is a valid reference.
    match unsafe { f(user, tile) } {
        0 => Ok(()),
        code => Err(code),
    }
}

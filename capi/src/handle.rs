//! The opaque objects a C caller owns (model, prepared model, plan): fixed-size, 8-aligned
//! storage, declared in the header so that a C program can put them in static memory or on
//! the stack, holding the engine's Rust value behind a tag word. The tag tells an object that
//! its set-up function filled from zeroed or stale memory (`AUTOSCALER_STATUS_BAD_HANDLE`).
//! Nothing is ever dropped: the values own no resources.
#![allow(unsafe_code)]

use core::mem::{align_of, size_of};

use autoscaler::{Model, Plan, Prepared};

use crate::status::Status;

/// 64-bit words of an `autoscaler_model`.
pub const AUTOSCALER_MODEL_WORDS: usize = 1024;
/// 64-bit words of an `autoscaler_plan`.
pub const AUTOSCALER_PLAN_WORDS: usize = 1024;
/// 64-bit words of an `autoscaler_prepared`.
pub const AUTOSCALER_PREPARED_WORDS: usize = 64;

/// A parsed model (`autoscaler_model_parse`). Opaque: set up and read only by the API's
/// functions. It refers to the blob it was parsed from, which must stay in place and
/// unchanged while the model is used; the object may be copied (`memcpy`) as a whole.
#[repr(C)]
pub struct AutoscalerModel {
    _opaque: [u64; AUTOSCALER_MODEL_WORDS],
}

/// A model prepared for one conv kernel (`autoscaler_prepare`). Opaque. It refers to the
/// model object and to the prepared memory, which must both stay in place while it is used.
#[repr(C)]
pub struct AutoscalerPrepared {
    _opaque: [u64; AUTOSCALER_PREPARED_WORDS],
}

/// The tiling of a run for one model, image size and configuration (`autoscaler_plan_new`).
/// Opaque; refers to nothing (it records which model it is for, by length and CRC).
#[repr(C)]
pub struct AutoscalerPlan {
    _opaque: [u64; AUTOSCALER_PLAN_WORDS],
}

/// The layout inside an object's storage: the tag, then the value.
#[repr(C)]
struct Slot<T> {
    tag: u64,
    value: T,
}

/// An opaque object type and the Rust value it holds.
pub(crate) trait Handle: Sized {
    /// The value held.
    type Value;
    /// Marks storage that holds a `Value` ("ASC" and a letter, and the ABI version).
    const TAG: u64;
}

impl Handle for AutoscalerModel {
    type Value = Model<'static>;
    const TAG: u64 = 0x4153_434d_0000_0001;
}

impl Handle for AutoscalerPrepared {
    type Value = Prepared<'static, 'static>;
    const TAG: u64 = 0x4153_4350_0000_0001;
}

impl Handle for AutoscalerPlan {
    type Value = Plan;
    const TAG: u64 = 0x4153_434c_0000_0001;
}

// Every value fits its storage on every target (the sizes are those of a 64-bit target; a
// 32-bit one uses less of the same storage).
const _: () = {
    assert!(size_of::<Slot<Model<'static>>>() <= size_of::<AutoscalerModel>());
    assert!(align_of::<Slot<Model<'static>>>() <= align_of::<AutoscalerModel>());
    assert!(size_of::<Slot<Prepared<'static, 'static>>>() <= size_of::<AutoscalerPrepared>());
    assert!(align_of::<Slot<Prepared<'static, 'static>>>() <= align_of::<AutoscalerPrepared>());
    assert!(size_of::<Slot<Plan>>() <= size_of::<AutoscalerPlan>());
    assert!(align_of::<Slot<Plan>>() <= align_of::<AutoscalerPlan>());
};

/// Puts `value` into `handle`'s storage and tags it; the old contents are overwritten, not
/// dropped (no value here owns anything).
pub(crate) fn put<H: Handle>(handle: &mut H, value: H::Value) {
    let slot = (handle as *mut H).cast::<Slot<H::Value>>();
    // SAFETY: `handle` is exclusive, and its storage is large and aligned enough for a slot
    // (the assertions above); `write` reads nothing of the old contents.
    unsafe { slot.write(Slot { tag: H::TAG, value }) };
}

/// The value in `handle`, if its storage is tagged as holding one.
pub(crate) fn get<H: Handle>(handle: &H) -> Result<&H::Value, Status> {
    let slot = (handle as *const H).cast::<Slot<H::Value>>();
    // SAFETY: the tag is the storage's first word, inside `handle`, and every bit pattern is a
    // valid u64.
    let tag = unsafe { core::ptr::addr_of!((*slot).tag).read() };
    if tag != H::TAG {
        return Err(Status::BadHandle);
    }
    // SAFETY: only `put` writes the tag, together with a valid value, and the value borrows
    // only what the set-up function's contract keeps valid while the object is used.
    Ok(unsafe { &(*slot).value })
}

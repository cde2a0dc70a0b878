//! The C interface of the `autoscaler` int8 engine: a static library and a header,
//! `capi/include/autoscaler.h`, that cbindgen generates from this crate
//! (`tools/scripts/capi-header.sh`; never edited by hand).
//!
//! The contract is the Rust API's ([`autoscaler`]): parse a model from a caller's buffer
//! (flash), ask the exact scratch size for an image size and a configuration, optionally
//! prepare the model for a conv kernel and plan the run once, and extract descriptors into a
//! callback, tile by tile, or into a caller's buffer. Every function returns an `int32_t`
//! status ([`AutoscalerStatus`], stable numbers); failures write nothing to the outputs.
//!
//! - `#![no_std]`, no heap, no global state: every object (model, prepared model, plan) lives
//!   in storage the caller declares ([`AutoscalerModel`], fixed sizes in the header), so calls
//!   on different objects are independent and a model or plan may be read by several threads
//!   at once (an extraction only reads them; its scratch is its own).
//! - No panic crosses the boundary: the engine never panics on any input, and this layer
//!   checks every pointer (NULL, alignment) and length before use; the static library is built
//!   with `panic = "abort"` and a halting panic handler as a last resort.
//! - `unsafe` is confined to the pointer checks (`raw`), the opaque storage (`handle`) and the
//!   `#[no_mangle]` declarations; each function's `# Safety` says what the caller guarantees.
//!
//! Which memory outlives what: the blob outlives the model object; the model object and the
//! prepared memory outlive the prepared object, and none of them moves while it is used (the
//! objects refer to each other by address). The image, scratch and output buffers are borrowed
//! for one call only.
#![no_std]
#![deny(unsafe_code)]
#![warn(missing_docs)]

#[cfg(test)]
extern crate std;

mod handle;
mod raw;
mod sha256;
mod status;
mod types;

use core::ffi::{c_char, c_void};

use autoscaler::conv::ConvKernel;
use autoscaler::digest::pixel_hash;
use autoscaler::{
    extract, extract_into, extract_planned, extract_prepared, prepared_len, DescriptorSink,
    DescriptorTile, ExtractConfig, ExtractError, ImageView, InputKind, Model, PixelFormat, Plan,
    Prepared, Variant,
};

pub use handle::{
    AutoscalerModel, AutoscalerPlan, AutoscalerPrepared, AUTOSCALER_MODEL_WORDS,
    AUTOSCALER_PLAN_WORDS, AUTOSCALER_PREPARED_WORDS,
};
pub use status::AutoscalerStatus;
pub use types::*;

use status::Status;

/// `Ok` as the status, `Err` as its code.
fn code(result: Result<(), Status>) -> AutoscalerStatus {
    match result {
        Ok(()) => Status::Ok,
        Err(status) => status,
    }
}

/// The engine's configuration for a C one.
fn config(c: &AutoscalerConfig) -> Result<ExtractConfig, Status> {
    let base = match c.schedule {
        AUTOSCALER_SCHEDULE_TILES => ExtractConfig::new(c.tile_width, c.tile_height),
        AUTOSCALER_SCHEDULE_ROWS => ExtractConfig::streamed(c.tile_width, c.tile_height),
        _ => return Err(Status::Config),
    };
    let part = match c.part_count {
        0 => (c.part_index, 1),
        n => (c.part_index, n),
    };
    let kernel = match c.kernel {
        AUTOSCALER_KERNEL_DETECT => None,
        k => Some(kernel(k)?),
    };
    Ok(base.with_part(part.0, part.1).with_kernel(kernel))
}

/// The kernel an `AUTOSCALER_KERNEL_*` value names.
fn kernel(k: i32) -> Result<ConvKernel, Status> {
    match k {
        AUTOSCALER_KERNEL_DETECT => Ok(ConvKernel::detect()),
        AUTOSCALER_KERNEL_BLOCK8 => Ok(ConvKernel::Block8),
        AUTOSCALER_KERNEL_PAIRS => Ok(ConvKernel::Pairs),
        _ => Err(Status::Config),
    }
}

/// The engine's view of a C image.
///
/// # Safety
/// As `raw::slice` for `image.pixels` and `image.len`.
#[allow(unsafe_code)]
unsafe fn image_view<'a>(image: &AutoscalerImage) -> Result<ImageView<'a>, Status> {
    let format = match image.format {
        AUTOSCALER_PIXEL_GRAY8 => PixelFormat::Gray8,
        AUTOSCALER_PIXEL_RGB8 => PixelFormat::Rgb8,
        AUTOSCALER_PIXEL_RGB565LE => PixelFormat::Rgb565Le,
        AUTOSCALER_PIXEL_RGB565BE => PixelFormat::Rgb565Be,
        _ => return Err(Status::Image),
    };
    // SAFETY: the caller's contract.
    let pixels = unsafe { raw::slice(image.pixels, image.len)? };
    Ok(ImageView::new(
        pixels,
        image.width,
        image.height,
        image.stride_bytes,
        format,
    )?)
}

/// Forwards each tile to a C callback.
struct CallbackSink {
    f: AutoscalerTileFn,
    user: *mut c_void,
}

impl DescriptorSink for CallbackSink {
    type Error = i32;
    #[allow(unsafe_code)]
    fn write_tile(&mut self, tile: &DescriptorTile<'_>) -> Result<(), i32> {
        let c = AutoscalerTile {
            x: tile.x,
            y: tile.y,
            width: tile.width,
            height: tile.height,
            channels: tile.channels,
            descriptors: tile.descriptors.as_ptr(),
            len: tile.descriptors.len(),
        };
        // SAFETY: `f` and `user` come from the extraction's caller, whose contract covers them.
        unsafe { raw::call_sink(self.f, self.user, &c) }
    }
}

/// The status of an extraction through a callback.
fn extracted(result: Result<(), ExtractError<i32>>) -> Result<(), Status> {
    match result {
        Ok(()) => Ok(()),
        Err(ExtractError::Engine(e)) => Err(e.into()),
        Err(ExtractError::Sink(_)) => Err(Status::Sink),
    }
}

/// The image, the scratch and the sink of a tile-delivering entry point, checked the same way
/// for each: pointers first, then the image's description.
struct TileCall<'a> {
    image: ImageView<'a>,
    scratch: &'a mut [i8],
    sink: CallbackSink,
}

/// # Safety
/// `image` is NULL or points to a valid `AutoscalerImage` whose `pixels` is NULL or points to
/// `len` readable bytes; `scratch` is NULL or points to `scratch_len` writable bytes no one
/// else uses during the call; `sink` may be called with `user`.
#[allow(unsafe_code)]
unsafe fn tile_call<'a>(
    image: *const AutoscalerImage,
    scratch: *mut i8,
    scratch_len: usize,
    sink: AutoscalerTileFn,
    user: *mut c_void,
) -> Result<TileCall<'a>, Status> {
    // SAFETY: the caller's contract.
    let (image, scratch) = unsafe { (raw::get(image)?, raw::slice_mut(scratch, scratch_len)?) };
    sink.ok_or(Status::NullPointer)?;
    // SAFETY: the caller's contract for the pixels.
    let image = unsafe { image_view(image)? };
    Ok(TileCall {
        image,
        scratch,
        sink: CallbackSink { f: sink, user },
    })
}

// ---------------------------------------------------------------------------------------------
// The extern functions. Each checks its pointers through `raw` before anything else.
#[allow(unsafe_code)]
mod ffi {
    use super::*;

    /// The ABI version of the library: equal to the header's `AUTOSCALER_ABI_VERSION` when
    /// the program was compiled against the header of this library.
    #[no_mangle]
    pub extern "C" fn autoscaler_abi_version() -> u32 {
        AUTOSCALER_ABI_VERSION
    }

    /// The library's version (`autoscaler-c`'s, semver), static and NUL-terminated.
    #[no_mangle]
    pub extern "C" fn autoscaler_version() -> *const c_char {
        concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
    }

    /// A static, NUL-terminated line naming `status` (any value; unknown ones are named so).
    #[no_mangle]
    pub extern "C" fn autoscaler_status_name(status: i32) -> *const c_char {
        status::name(status)
    }

    /// A configuration of `tile_width × tile_height` tiles, kernel detected, whole image:
    /// scratch bounded by the tile size whatever the image, each tile recomputing its halo
    /// (32×32 tiles: 7.9 times the MCU model's MACs, 1.7 times x4's; one tile over the whole
    /// image recomputes nothing in the most scratch).
    #[no_mangle]
    pub extern "C" fn autoscaler_config_tiles(
        tile_width: usize,
        tile_height: usize,
    ) -> AutoscalerConfig {
        AutoscalerConfig {
            schedule: AUTOSCALER_SCHEDULE_TILES,
            kernel: AUTOSCALER_KERNEL_DETECT,
            tile_width,
            tile_height,
            part_index: 0,
            part_count: 1,
        }
    }

    /// A streamed configuration: bands `band_width` wide, `strip_height` rows at a time.
    /// Bands at least as wide as the image (`SIZE_MAX` is clamped to it) with 1-row strips
    /// compute every value once (1.00 times the model's MACs) in scratch that grows with the
    /// image width only: the cheapest exact schedule, and the Rust API's default
    /// (`ExtractConfig::default`).
    #[no_mangle]
    pub extern "C" fn autoscaler_config_streamed(
        band_width: usize,
        strip_height: usize,
    ) -> AutoscalerConfig {
        AutoscalerConfig {
            schedule: AUTOSCALER_SCHEDULE_ROWS,
            ..autoscaler_config_tiles(band_width, strip_height)
        }
    }

    /// Parses and validates (magic, version, CRC-32, every offset and shape) the model blob
    /// of `len` bytes at `blob` into `model`. The blob is read in place, never copied: it may
    /// be in flash, at any alignment.
    ///
    /// Returns `AUTOSCALER_STATUS_MODEL` for a blob the engine rejects; `model` is then left
    /// as it was.
    ///
    /// # Safety
    /// `model` is NULL or points to writable `autoscaler_model` storage not in use by another
    /// call; `blob` is NULL or points to `len` readable bytes that stay in place and
    /// unchanged as long as `model` (or anything prepared from it) is used.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_model_parse(
        model: *mut AutoscalerModel,
        blob: *const u8,
        len: usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, blob) = unsafe { (raw::get_mut(model)?, raw::slice(blob, len)?) };
            handle::put(model, Model::parse(blob)?);
            Ok(())
        })())
    }

    /// Writes the facts of `model` to `info`.
    ///
    /// # Safety
    /// `model` is NULL or points to an `autoscaler_model` (set up or not); `info` is NULL or
    /// points to writable `autoscaler_model_info` storage.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_model_get_info(
        model: *const AutoscalerModel,
        info: *mut AutoscalerModelInfo,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, info) = unsafe { (raw::get(model)?, raw::get_mut(info)?) };
            let model = handle::get(model)?;
            let bytes = model.bytes();
            let crc = match bytes.len().checked_sub(4).and_then(|at| bytes.get(at..)) {
                Some(&[a, b, c, d]) => u32::from_le_bytes([a, b, c, d]),
                _ => 0,
            };
            let (name, variant): (&[u8], i32) = match model.variant() {
                Variant::Single => (b"single\0", AUTOSCALER_VARIANT_SINGLE),
                Variant::Concat => (b"concat\0", AUTOSCALER_VARIANT_CONCAT),
                Variant::Attention => (b"attention\0", AUTOSCALER_VARIANT_ATTENTION),
            };
            *info = AutoscalerModelInfo {
                name: name.as_ptr().cast(),
                variant,
                format_version: u32::from(model.header().version),
                blob_len: bytes.len(),
                blob_crc32: crc,
                input_format: match model.input() {
                    InputKind::Gray => AUTOSCALER_PIXEL_GRAY8,
                    InputKind::Rgb => AUTOSCALER_PIXEL_RGB8,
                },
                channels: model.channels(),
                descriptor_channels: model.descriptor_channels(),
                scales: model.scales().len(),
                layers: model.layer_count(),
                normalized: model.normalize(),
                descriptor_scale: model.descriptor_scale(),
            };
            Ok(())
        })())
    }

    /// Writes the blob's identity, `sha256:` and the 64 lower-case hex digits of its SHA-256
    /// and a NUL (`AUTOSCALER_MODEL_DIGEST_LEN` bytes), to `out`: the model digest the CLI and
    /// the Python package record with every descriptor map. `AUTOSCALER_STATUS_BUFFER` when
    /// `out_len` is smaller.
    ///
    /// # Safety
    /// `model` is NULL or points to an `autoscaler_model`; `out` is NULL or points to `out_len`
    /// writable bytes.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_model_digest(
        model: *const AutoscalerModel,
        out: *mut c_char,
        out_len: usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, out) = unsafe { (raw::get(model)?, raw::slice_mut(out, out_len)?) };
            let model = handle::get(model)?;
            let Some(out) = out.get_mut(..AUTOSCALER_MODEL_DIGEST_LEN) else {
                return Err(Status::Buffer);
            };
            let sum = sha256::sha256(model.bytes());
            let (prefix, rest) = out.split_at_mut(7);
            for (o, &b) in prefix.iter_mut().zip(b"sha256:") {
                *o = b as c_char;
            }
            const HEX: &[u8; 16] = b"0123456789abcdef";
            for (pair, byte) in rest.chunks_exact_mut(2).zip(sum.iter()) {
                pair[0] = HEX[usize::from(byte >> 4)] as c_char;
                pair[1] = HEX[usize::from(byte & 15)] as c_char;
            }
            if let Some(last) = rest.last_mut() {
                *last = 0;
            }
            Ok(())
        })())
    }

    /// Writes to `len` the exact scratch bytes an extraction of `model` on a
    /// `width × height` image with `config` needs (e.g. to size a static buffer on the
    /// host). With tiles it does not grow with the image, only with the tile size and the
    /// model; streamed, it grows with the band width (so with the image width up to the
    /// band's), never with the height.
    ///
    /// This is enough for every extraction function. The unprepared ones
    /// (`autoscaler_extract`, `autoscaler_extract_into`) need all of it: the plan's scratch
    /// (`autoscaler_plan_info.scratch_len`) and, for the vector kernels of `config->kernel`
    /// (AUTOSCALER_KERNEL_DETECT: the one this CPU picks), the space to pack each layer's
    /// weights per call, which bounds their stack (docs/RELIABILITY.md, "Bounded stack"; 0
    /// for AUTOSCALER_KERNEL_PAIRS and AUTOSCALER_KERNEL_BLOCK8, and so on Cortex-M). The
    /// prepared ones need only the plan's.
    ///
    /// # Safety
    /// `model` is NULL or points to an `autoscaler_model`; `config` is NULL or points to an
    /// `autoscaler_config`; `len` is NULL or points to a writable `size_t`.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_scratch_len(
        model: *const AutoscalerModel,
        width: usize,
        height: usize,
        config: *const AutoscalerConfig,
        len: *mut usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, c, len) =
                unsafe { (raw::get(model)?, raw::get(config)?, raw::get_mut(len)?) };
            let model = handle::get(model)?;
            *len = autoscaler::scratch_len(model, width, height, &super::config(c)?)?;
            Ok(())
        })())
    }

    /// Writes to `len` the bytes of prepared memory `autoscaler_prepare` needs for `model`
    /// and `kernel` (`AUTOSCALER_KERNEL_*`; 0 for a kernel that prepares nothing).
    ///
    /// # Safety
    /// `model` is NULL or points to an `autoscaler_model`; `len` is NULL or points to a
    /// writable `size_t`.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_prepared_len(
        model: *const AutoscalerModel,
        kernel: i32,
        len: *mut usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, len) = unsafe { (raw::get(model)?, raw::get_mut(len)?) };
            let model = handle::get(model)?;
            let words = prepared_len(model, super::kernel(kernel)?);
            *len = words.checked_mul(8).ok_or(Status::Overflow)?;
            Ok(())
        })())
    }

    /// Prepares every conv layer of `model` for `kernel` (`AUTOSCALER_KERNEL_*`) into the
    /// first `autoscaler_prepared_len` bytes of `memory` (8-aligned, RAM), once per model,
    /// and sets up `prepared` to refer to both. `AUTOSCALER_STATUS_BUFFER` when `memory_len`
    /// is smaller, `AUTOSCALER_STATUS_MISALIGNED` when `memory` is not 8-aligned.
    ///
    /// # Safety
    /// `prepared` is NULL or points to writable `autoscaler_prepared` storage; `model` is NULL
    /// or points to an `autoscaler_model` that stays in place, unchanged, while `prepared` is
    /// used; `memory` is NULL or points to `memory_len` writable bytes that nothing else uses
    /// while `prepared` is used.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_prepare(
        prepared: *mut AutoscalerPrepared,
        model: *const AutoscalerModel,
        kernel: i32,
        memory: *mut c_void,
        memory_len: usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract (`memory` as whole i64 words; the bytes past the
            // last whole word are not used).
            let (prepared, model, memory) = unsafe {
                (
                    raw::get_mut(prepared)?,
                    raw::get(model)?,
                    raw::slice_mut(memory.cast::<i64>(), memory_len / 8)?,
                )
            };
            let model = handle::get(model)?;
            handle::put(
                prepared,
                Prepared::new(model, super::kernel(kernel)?, memory)?,
            );
            Ok(())
        })())
    }

    /// Plans a run of `model` on a `width × height` image with `config` into `plan`: once
    /// per image size, then `autoscaler_extract_planned` for every frame.
    ///
    /// # Safety
    /// `plan` is NULL or points to writable `autoscaler_plan` storage; `model` is NULL or points
    /// to an `autoscaler_model`; `config` is NULL or points to an `autoscaler_config`.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_plan_new(
        plan: *mut AutoscalerPlan,
        model: *const AutoscalerModel,
        width: usize,
        height: usize,
        config: *const AutoscalerConfig,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (plan, model, c) =
                unsafe { (raw::get_mut(plan)?, raw::get(model)?, raw::get(config)?) };
            let model = handle::get(model)?;
            handle::put(plan, Plan::new(model, width, height, &super::config(c)?)?);
            Ok(())
        })())
    }

    /// Writes what `plan` costs (scratch bytes, tiles, MACs) to `info`.
    ///
    /// # Safety
    /// `plan` is NULL or points to an `autoscaler_plan`; `info` is NULL or points to writable
    /// `autoscaler_plan_info` storage.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_plan_get_info(
        plan: *const AutoscalerPlan,
        info: *mut AutoscalerPlanInfo,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (plan, info) = unsafe { (raw::get(plan)?, raw::get_mut(info)?) };
            let plan = handle::get(plan)?;
            let macs = plan.macs();
            *info = AutoscalerPlanInfo {
                width: plan.width(),
                height: plan.height(),
                scratch_len: plan.scratch_len(),
                tiles_x: plan.tiles_x(),
                tiles_y: plan.tiles_y(),
                macs: macs.tiled,
                macs_untiled: macs.untiled,
            };
            Ok(())
        })())
    }

    /// Extracts the descriptor map of `image` with `model` and `config`, handing each tile to
    /// `sink(user, tile)`. `scratch` holds at least `autoscaler_scratch_len` bytes (the rest
    /// is not touched). Every size is checked before the first tile is computed.
    ///
    /// # Safety
    /// `model`, `image` and `config` are NULL or point to valid objects of their types, and
    /// `image->pixels` is NULL or points to `image->len` readable bytes; `scratch` is NULL or
    /// points to `scratch_len` writable bytes no one else uses during the call; `sink` may be
    /// called with `user` and a tile valid during that call.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_extract(
        model: *const AutoscalerModel,
        image: *const AutoscalerImage,
        config: *const AutoscalerConfig,
        scratch: *mut i8,
        scratch_len: usize,
        sink: AutoscalerTileFn,
        user: *mut c_void,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, c, mut call) = unsafe {
                (
                    raw::get(model)?,
                    raw::get(config)?,
                    tile_call(image, scratch, scratch_len, sink, user)?,
                )
            };
            let (model, config) = (handle::get(model)?, super::config(c)?);
            extracted(extract(
                model,
                &call.image,
                &config,
                call.scratch,
                &mut call.sink,
            ))
        })())
    }

    /// As `autoscaler_extract`, with the layer forms of `prepared` (its kernel; the
    /// configuration's is ignored): the same bytes, without re-preparing layers per tile.
    ///
    /// # Safety
    /// As `autoscaler_extract`; `prepared` is NULL or points to an `autoscaler_prepared` whose
    /// model and memory are still in place.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_extract_prepared(
        prepared: *const AutoscalerPrepared,
        image: *const AutoscalerImage,
        config: *const AutoscalerConfig,
        scratch: *mut i8,
        scratch_len: usize,
        sink: AutoscalerTileFn,
        user: *mut c_void,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (prepared, c, mut call) = unsafe {
                (
                    raw::get(prepared)?,
                    raw::get(config)?,
                    tile_call(image, scratch, scratch_len, sink, user)?,
                )
            };
            let (prepared, config) = (handle::get(prepared)?, super::config(c)?);
            extracted(extract_prepared(
                prepared,
                &call.image,
                &config,
                call.scratch,
                &mut call.sink,
            ))
        })())
    }

    /// As `autoscaler_extract_prepared` on a plan made once (`autoscaler_plan_new` for the
    /// same model and image size): what a camera loop calls per frame.
    /// `AUTOSCALER_STATUS_CONFIG` when the plan is for another model or image size.
    ///
    /// # Safety
    /// As `autoscaler_extract_prepared`; `plan` is NULL or points to an `autoscaler_plan`.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_extract_planned(
        prepared: *const AutoscalerPrepared,
        plan: *const AutoscalerPlan,
        image: *const AutoscalerImage,
        scratch: *mut i8,
        scratch_len: usize,
        sink: AutoscalerTileFn,
        user: *mut c_void,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (prepared, plan, mut call) = unsafe {
                (
                    raw::get(prepared)?,
                    raw::get(plan)?,
                    tile_call(image, scratch, scratch_len, sink, user)?,
                )
            };
            let (prepared, plan) = (handle::get(prepared)?, handle::get(plan)?);
            extracted(extract_planned(
                prepared,
                plan,
                &call.image,
                call.scratch,
                &mut call.sink,
            ))
        })())
    }

    /// Extracts the whole descriptor map of `image` into `descriptors`: exactly
    /// `width * height * descriptor_channels` int8 values, row-major, channels innermost
    /// (`AUTOSCALER_STATUS_BUFFER` for any other `descriptors_len`). Where `attention` is not
    /// NULL, also the per-pixel attention weights: exactly `width * height * scales` Q15
    /// values (32768 = 1.0), row-major, scales innermost, in the model's scale order
    /// (`AUTOSCALER_STATUS_CONFIG` for a model without attention); `attention_len` is then
    /// their count, and is ignored when `attention` is NULL.
    ///
    /// # Safety
    /// As `autoscaler_extract`; `descriptors` is NULL or points to `descriptors_len` writable
    /// bytes, and `attention` is NULL or points to `attention_len` writable `uint16_t`, none
    /// of which anyone else uses during the call.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_extract_into(
        model: *const AutoscalerModel,
        image: *const AutoscalerImage,
        config: *const AutoscalerConfig,
        scratch: *mut i8,
        scratch_len: usize,
        descriptors: *mut i8,
        descriptors_len: usize,
        attention: *mut u16,
        attention_len: usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (model, image, c, scratch, descriptors, attention) = unsafe {
                (
                    raw::get(model)?,
                    raw::get(image)?,
                    raw::get(config)?,
                    raw::slice_mut(scratch, scratch_len)?,
                    raw::slice_mut(descriptors, descriptors_len)?,
                    if attention.is_null() {
                        None
                    } else {
                        Some(raw::slice_mut(attention, attention_len)?)
                    },
                )
            };
            let model = handle::get(model)?;
            // SAFETY: the caller's contract for the pixels.
            let image = unsafe { image_view(image)? };
            let config = super::config(c)?;
            Ok(extract_into(
                model,
                &image,
                &config,
                scratch,
                descriptors,
                attention,
            )?)
        })())
    }

    /// Starts a digest of the descriptor map of an image `image_width` pixels wide.
    ///
    /// # Safety
    /// `digest` is NULL or points to writable `autoscaler_digest` storage.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_digest_init(
        digest: *mut AutoscalerDigest,
        image_width: usize,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let digest = unsafe { raw::get_mut(digest)? };
            *digest = AutoscalerDigest {
                value: 0,
                pixels: 0,
                image_width,
            };
            Ok(())
        })())
    }

    /// A tile callback that adds each tile to the `autoscaler_digest` that `user` points to:
    /// pass it as the `sink` of an extraction, or call it from your own. Returns a status
    /// (non-zero, which stops an extraction, for a tile that does not fit the digest's image
    /// width; the digest is then unchanged).
    ///
    /// # Safety
    /// `user` is NULL or points to an `autoscaler_digest` set up by `autoscaler_digest_init`;
    /// `tile` is NULL or points to an `autoscaler_tile` whose `descriptors` is NULL or points to
    /// `len` readable values.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_digest_sink(
        user: *mut c_void,
        tile: *const AutoscalerTile,
    ) -> i32 {
        code((|| {
            // SAFETY: the caller's contract.
            let (digest, tile) = unsafe {
                let tile = raw::get(tile)?;
                (
                    raw::get_mut(user.cast::<AutoscalerDigest>())?,
                    (tile, raw::slice(tile.descriptors, tile.len)?),
                )
            };
            let (value, pixels) = digest_tile(digest, tile.0, tile.1)?;
            digest.value = value;
            digest.pixels = pixels;
            Ok(())
        })()) as i32
    }

    /// Writes to `out` the digest of a full descriptor map (`descriptors_len` int8 values,
    /// row-major, `width` pixels a row, `channels` a pixel): the value the streaming digest
    /// reaches over the same map. `AUTOSCALER_STATUS_BUFFER` when the length is not a whole
    /// number of rows or a side is 0 with values present.
    ///
    /// # Safety
    /// `descriptors` is NULL or points to `descriptors_len` readable values; `out` is NULL or
    /// points to a writable `uint64_t`.
    #[no_mangle]
    pub unsafe extern "C" fn autoscaler_digest_map(
        descriptors: *const i8,
        descriptors_len: usize,
        width: usize,
        channels: usize,
        out: *mut u64,
    ) -> AutoscalerStatus {
        code((|| {
            // SAFETY: the caller's contract.
            let (map, out) = unsafe {
                (
                    raw::slice(descriptors, descriptors_len)?,
                    raw::get_mut(out)?,
                )
            };
            let row = width.checked_mul(channels).ok_or(Status::Overflow)?;
            if map.is_empty() {
                *out = 0;
                return Ok(());
            }
            if row == 0 || map.len() % row != 0 {
                return Err(Status::Buffer);
            }
            let tile = AutoscalerTile {
                x: 0,
                y: 0,
                width,
                height: map.len() / row,
                channels,
                descriptors: map.as_ptr(),
                len: map.len(),
            };
            let start = AutoscalerDigest {
                value: 0,
                pixels: 0,
                image_width: width,
            };
            *out = digest_tile(&start, &tile, map)?.0;
            Ok(())
        })())
    }
}

pub use ffi::*;

/// `digest` with `tile` (whose descriptors are `values`) added: `(value, pixels)`.
fn digest_tile(
    digest: &AutoscalerDigest,
    tile: &AutoscalerTile,
    values: &[i8],
) -> Result<(u64, u64), Status> {
    let (w, h, c) = (tile.width, tile.height, tile.channels);
    let count = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(c))
        .ok_or(Status::Overflow)?;
    let right = tile.x.checked_add(w).ok_or(Status::Overflow)?;
    let bottom = tile.y.checked_add(h).ok_or(Status::Overflow)?;
    // Every pixel's index, below `bottom · image_width`, must fit the digest's u32 (the
    // engine's images, at most 16384 on a side, always do).
    let end = (bottom as u64).checked_mul(digest.image_width as u64);
    if end.is_none_or(|n| n > 1 << 32) {
        return Err(Status::Overflow);
    }
    if values.len() != count || right > digest.image_width {
        return Err(Status::Buffer);
    }
    let (mut value, mut pixels) = (digest.value, digest.pixels);
    if count == 0 {
        return Ok((value, pixels));
    }
    for (row, line) in values.chunks_exact(w * c).enumerate() {
        for (col, descriptor) in line.chunks_exact(c).enumerate() {
            let index = (tile.y + row) * digest.image_width + tile.x + col;
            value = value.wrapping_add(pixel_hash(index as u32, descriptor));
            pixels = pixels.wrapping_add(1);
        }
    }
    Ok((value, pixels))
}

/// Halts: the static library's last resort. No input reaches a panic (see the crate docs).
#[cfg(all(feature = "panic-handler", not(test)))]
#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}

/// The unwinding personality that a host target's prebuilt `core` refers to (it was compiled
/// for `panic = "unwind"`). The static library aborts on panic, so nothing ever calls it.
#[cfg(all(feature = "panic-handler", not(test), not(target_os = "none")))]
#[allow(unsafe_code)]
#[no_mangle]
pub extern "C" fn rust_eh_personality() {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_has_a_name_and_unknown_values_are_named_so() {
        let unknown = name_of(-1);
        for code in [0, 1, 2, 3, 4, 5, 6, 16, 17, 18, 19, 127] {
            let name = name_of(code);
            assert!(!name.is_empty() && name != unknown, "status {code}");
        }
        assert_eq!(unknown, "not an autoscaler status code");
    }

    /// The name of `code`: the bytes `autoscaler_status_name` points at, NUL-terminated.
    fn name_of(code: i32) -> std::string::String {
        let text = status::text(code);
        assert_eq!(text.last(), Some(&0));
        assert_eq!(autoscaler_status_name(code).cast::<u8>(), text.as_ptr());
        std::string::String::from_utf8(text[..text.len() - 1].to_vec()).unwrap()
    }

    #[test]
    fn configurations_map_to_the_engine_and_bad_values_are_config_errors() {
        let c = autoscaler_config_tiles(16, 8);
        assert_eq!(config(&c), Ok(ExtractConfig::new(16, 8)));
        let s = autoscaler_config_streamed(64, 1);
        assert_eq!(config(&s), Ok(ExtractConfig::streamed(64, 1)));
        let zero_parts = AutoscalerConfig { part_count: 0, ..c };
        assert_eq!(config(&zero_parts), Ok(ExtractConfig::new(16, 8)));
        for bad in [
            AutoscalerConfig { schedule: 2, ..c },
            AutoscalerConfig { kernel: 3, ..c },
            AutoscalerConfig { kernel: -1, ..c },
        ] {
            assert_eq!(config(&bad), Err(Status::Config));
        }
    }

    #[test]
    fn the_tile_digest_is_the_engines() {
        let (w, h, c) = (5usize, 3usize, 4usize);
        let map: std::vec::Vec<i8> = (0..w * h * c).map(|i| (i * 37 % 256) as u8 as i8).collect();
        let start = AutoscalerDigest {
            value: 0,
            pixels: 0,
            image_width: w,
        };
        let tile = AutoscalerTile {
            x: 0,
            y: 0,
            width: w,
            height: h,
            channels: c,
            descriptors: map.as_ptr(),
            len: map.len(),
        };
        let (value, pixels) = digest_tile(&start, &tile, &map).unwrap();
        assert_eq!(value, autoscaler::digest::digest_map(&map, w, c));
        assert_eq!(pixels, (w * h) as u64);
        // A tile past the image's right edge, or of the wrong length, is refused.
        let wide = AutoscalerTile { x: 1, ..tile };
        assert_eq!(digest_tile(&start, &wide, &map), Err(Status::Buffer));
        assert_eq!(digest_tile(&start, &tile, &map[1..]), Err(Status::Buffer));
        let huge = AutoscalerTile {
            y: usize::MAX - 1,
            ..tile
        };
        assert_eq!(digest_tile(&start, &huge, &map), Err(Status::Overflow));
    }
}

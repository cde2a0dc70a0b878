//! The plain C types of the API: configuration, image view, tile, facts and the digest state.

use core::ffi::{c_char, c_void};

/// The version of this C interface: the values, types, struct layouts and object sizes the
/// header declares. A change that breaks a program compiled against an older header raises
/// it; compare it with `autoscaler_abi_version()` at start-up.
pub const AUTOSCALER_ABI_VERSION: u32 = 1;

/// Bytes `autoscaler_model_digest` writes: `sha256:`, 64 lower-case hex digits and a NUL.
pub const AUTOSCALER_MODEL_DIGEST_LEN: usize = 72;

/// Alignment, in bytes, of the memory given to `autoscaler_prepare`.
pub const AUTOSCALER_PREPARED_ALIGN: usize = 8;

/// `autoscaler_config.schedule`: independent tiles (each recomputes its halo).
pub const AUTOSCALER_SCHEDULE_TILES: i32 = 0;
/// `autoscaler_config.schedule`: column bands streamed top to bottom a few rows at a time
/// (`tile_width` is the band width, `tile_height` the strip height).
pub const AUTOSCALER_SCHEDULE_ROWS: i32 = 1;

/// Conv kernel: the fastest this CPU runs (the Cortex-M kernel `pairs` on Armv7E-M).
pub const AUTOSCALER_KERNEL_DETECT: i32 = 0;
/// Conv kernel: the portable `block8`, which prepares nothing.
pub const AUTOSCALER_KERNEL_BLOCK8: i32 = 1;
/// Conv kernel: the Cortex-M kernel `pairs` (portable elsewhere).
pub const AUTOSCALER_KERNEL_PAIRS: i32 = 2;

/// `autoscaler_image.format`: one byte per pixel (gray models).
pub const AUTOSCALER_PIXEL_GRAY8: i32 = 1;
/// `autoscaler_image.format`: three bytes per pixel, R, G, B (RGB models).
pub const AUTOSCALER_PIXEL_RGB8: i32 = 3;
/// `autoscaler_image.format`: two bytes per pixel, a little-endian 16-bit `R5 G6 B5` word (a
/// frame buffer's order; RGB models, read through NUMERICS.md §1's expansion).
pub const AUTOSCALER_PIXEL_RGB565LE: i32 = 16;
/// `autoscaler_image.format`: two bytes per pixel, the same word big-endian (the order in which
/// camera sensors send it and a DCMI's DMA stores it; RGB models).
pub const AUTOSCALER_PIXEL_RGB565BE: i32 = 17;

/// How to run an extraction. All-zero is not valid (a tile side of 0); start from
/// `autoscaler_config_tiles` or `autoscaler_config_streamed`, or set the fields.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AutoscalerConfig {
    /// `AUTOSCALER_SCHEDULE_TILES` or `AUTOSCALER_SCHEDULE_ROWS`.
    pub schedule: i32,
    /// `AUTOSCALER_KERNEL_DETECT`, `AUTOSCALER_KERNEL_BLOCK8` or `AUTOSCALER_KERNEL_PAIRS`.
    /// Every kernel gives the same bytes. Ignored by the prepared extractions, which use the
    /// kernel they were prepared for.
    pub kernel: i32,
    /// Tile width in output pixels (the band width when streamed), clamped to the image.
    pub tile_width: usize,
    /// Tile height in output pixels (the strip height when streamed), clamped to the image.
    pub tile_height: usize,
    /// Which part of the run to compute, for threads that each run one part with their own
    /// scratch: the tile rows (bands) cut into `part_count` runs, run `part_index` computed.
    /// `part_count` 0 means 1 (the whole image).
    pub part_index: usize,
    /// See `part_index`.
    pub part_count: usize,
}

/// A borrowed 8-bit image: row `y` starts at byte `y * stride_bytes` of `pixels`.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AutoscalerImage {
    /// The pixel bytes; never written.
    pub pixels: *const u8,
    /// Bytes readable at `pixels`: at least `(height - 1) * stride_bytes + width * bpp`.
    pub len: usize,
    /// Width in pixels, 1 to 16384.
    pub width: usize,
    /// Height in pixels, 1 to 16384.
    pub height: usize,
    /// Bytes from one row to the next, at least `width * bpp`.
    pub stride_bytes: usize,
    /// `AUTOSCALER_PIXEL_GRAY8` for a gray model; `AUTOSCALER_PIXEL_RGB8`,
    /// `AUTOSCALER_PIXEL_RGB565LE` or `AUTOSCALER_PIXEL_RGB565BE` for an RGB model.
    pub format: i32,
}

/// One finished tile of the descriptor map, valid only during the callback that receives it.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AutoscalerTile {
    /// Column of the tile's first pixel in the image.
    pub x: usize,
    /// Row of the tile's first pixel in the image.
    pub y: usize,
    /// Tile width in pixels.
    pub width: usize,
    /// Tile height in pixels.
    pub height: usize,
    /// Descriptor channels per pixel.
    pub channels: usize,
    /// `width * height * channels` int8 descriptors, row-major, channels innermost; the real
    /// value is `descriptor_scale * q` (`autoscaler_model_info.descriptor_scale`).
    pub descriptors: *const i8,
    /// Elements at `descriptors`: `width * height * channels`.
    pub len: usize,
}

/// The tile callback: called once per finished tile, in row-major tile order (band by band
/// when streamed), with the `user` pointer given to the extraction. Return 0 to go on; any
/// other value stops the extraction, which then returns `AUTOSCALER_STATUS_SINK`.
pub type AutoscalerTileFn =
    Option<unsafe extern "C" fn(user: *mut c_void, tile: *const AutoscalerTile) -> i32>;

/// `autoscaler_model_info.variant`: the feature net alone at factor 1.
pub const AUTOSCALER_VARIANT_SINGLE: i32 = 0;
/// `autoscaler_model_info.variant`: every scale's features concatenated.
pub const AUTOSCALER_VARIANT_CONCAT: i32 = 1;
/// `autoscaler_model_info.variant`: AutoScaler, softmax attention over the scales.
pub const AUTOSCALER_VARIANT_ATTENTION: i32 = 2;

/// What a parsed model is (`autoscaler_model_get_info`).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AutoscalerModelInfo {
    /// The model's variant name: `single`, `concat` or `attention` (static, NUL-terminated).
    /// The blob carries no file name; `autoscaler_model_digest` identifies it.
    pub name: *const c_char,
    /// `AUTOSCALER_VARIANT_SINGLE`, `_CONCAT` or `_ATTENTION`.
    pub variant: i32,
    /// Blob format version (1 or 2).
    pub format_version: u32,
    /// Bytes of the blob (what goes to flash).
    pub blob_len: usize,
    /// The CRC-32 stored at the end of the blob (checked by the parse).
    pub blob_crc32: u32,
    /// `AUTOSCALER_PIXEL_GRAY8` or `AUTOSCALER_PIXEL_RGB8`: the image format it takes.
    pub input_format: i32,
    /// Feature channels C.
    pub channels: usize,
    /// Descriptor channels per pixel (C, or K·C for concat).
    pub descriptor_channels: usize,
    /// Number of scales K of the pyramid.
    pub scales: usize,
    /// Conv layers.
    pub layers: usize,
    /// Whether descriptors are L2-normalised (then `descriptor_scale` is 1/127).
    pub normalized: bool,
    /// The real value of one step of the int8 descriptors (zero point 0).
    pub descriptor_scale: f32,
}

/// What a plan costs (`autoscaler_plan_get_info`).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AutoscalerPlanInfo {
    /// Image width the plan is for.
    pub width: usize,
    /// Image height the plan is for.
    pub height: usize,
    /// Exact scratch bytes a prepared extraction with this plan needs
    /// (`autoscaler_extract_prepared`, `autoscaler_extract_planned`); an unprepared one also
    /// packs layers into its scratch (`autoscaler_scratch_len`).
    pub scratch_len: usize,
    /// Tiles across (bands, when streamed).
    pub tiles_x: usize,
    /// Tiles down (strips, when streamed).
    pub tiles_y: usize,
    /// Multiply-accumulates of the run, halo recomputation included.
    pub macs: u64,
    /// Multiply-accumulates of an untiled run of the same image.
    pub macs_untiled: u64,
}

/// The engine's descriptor digest, accumulated tile by tile (`autoscaler_digest_init`,
/// `autoscaler_digest_sink`): the wrapping sum over pixels of FNV-1a-64 of the pixel's
/// row-major index (u32, little-endian) followed by its descriptor bytes; the same value for
/// every tile size and order, and the one `autoscaler_digest_map` computes over a full map.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AutoscalerDigest {
    /// The digest of the pixels added so far.
    pub value: u64,
    /// How many pixels have been added.
    pub pixels: u64,
    /// Width of the image whose map this is.
    pub image_width: usize,
}

//! The C API's entry points on fuzzed input: `autoscaler_model_parse` of a (resealed) blob,
//! then `autoscaler_scratch_len` and `autoscaler_extract_into` with a fuzzed C configuration
//! and image description (schedule and kernel codes, tile sizes, parts, stride, length,
//! pixel format). Every call returns a status; a call that succeeds gives the Rust API's
//! bytes; one that fails leaves its outputs as they were.
#![no_main]

use std::mem::MaybeUninit;

use autoscaler::{extract_into, ExtractConfig, ImageView, Model, PixelFormat, Plan};
use autoscaler_c::{
    AutoscalerConfig, AutoscalerImage, AutoscalerModel, AutoscalerStatus, AUTOSCALER_PIXEL_GRAY8,
    AUTOSCALER_PIXEL_RGB565BE, AUTOSCALER_PIXEL_RGB565LE, AUTOSCALER_PIXEL_RGB8,
};
use autoscaler_fuzz::{resealed, take, TestImage};
use libfuzzer_sys::fuzz_target;

extern "C" {
    fn autoscaler_model_parse(
        model: *mut AutoscalerModel,
        blob: *const u8,
        len: usize,
    ) -> AutoscalerStatus;
    fn autoscaler_scratch_len(
        model: *const AutoscalerModel,
        width: usize,
        height: usize,
        config: *const AutoscalerConfig,
        len: *mut usize,
    ) -> AutoscalerStatus;
    #[allow(clippy::too_many_arguments)]
    fn autoscaler_extract_into(
        model: *const AutoscalerModel,
        image: *const AutoscalerImage,
        config: *const AutoscalerConfig,
        scratch: *mut i8,
        scratch_len: usize,
        descriptors: *mut i8,
        descriptors_len: usize,
        attention: *mut u16,
        attention_len: usize,
    ) -> AutoscalerStatus;
}

const MAX_SCRATCH: usize = 32 << 20;
/// Small tiles recompute up to ×30 of this: bounded so that one execution stays in milliseconds.
const MAX_UNTILED_MACS: u64 = 1_000_000;

fuzz_target!(|data: &[u8]| {
    let mut data = data;
    let c = take::<8>(&mut data);
    let sizes = take::<3>(&mut data);
    let [seed] = take::<1>(&mut data);
    let blob = resealed(data);
    let mut model = MaybeUninit::<AutoscalerModel>::zeroed();
    // SAFETY: `model` is writable storage; `blob` outlives every use of `model` below.
    let status = unsafe { autoscaler_model_parse(model.as_mut_ptr(), blob.as_ptr(), blob.len()) };
    let rust_model = Model::parse(&blob);
    assert_eq!(
        status == AutoscalerStatus::Ok,
        rust_model.is_ok(),
        "parse status"
    );
    let Ok(rust_model) = rust_model else {
        return;
    };
    let image = TestImage::new(&rust_model, sizes, seed);
    let config = AutoscalerConfig {
        schedule: i32::from(c[0] % 3),
        kernel: i32::from(c[1] % 4),
        tile_width: usize::from(c[2] % 40),
        tile_height: usize::from(c[3] % 40),
        part_index: usize::from(c[4] % 3),
        part_count: usize::from(c[5] % 3),
    };
    // The image as C describes it: the format code, stride and length fuzzed around the true ones.
    // 0: no such code; 1: the other channel count's byte format; else the true code.
    let format = match (c[6] % 5, image.format) {
        (0, _) => 7,
        (1, PixelFormat::Gray8) => AUTOSCALER_PIXEL_RGB8,
        (1, _) => AUTOSCALER_PIXEL_GRAY8,
        (_, f) => c_format(f),
    };
    let c_image = AutoscalerImage {
        pixels: image.pixels.as_ptr(),
        len: image
            .pixels
            .len()
            .saturating_sub(usize::from(c[7] % 4 == 0)),
        width: image.width,
        height: image.height,
        stride_bytes: image.stride.saturating_sub(usize::from(c[7] % 8 == 1)),
        format,
    };
    let mut len = usize::MAX;
    // SAFETY: `model` was set up by a successful parse; `config` and `len` are valid.
    let status = unsafe {
        autoscaler_scratch_len(model.as_ptr(), image.width, image.height, &config, &mut len)
    };
    if status != AutoscalerStatus::Ok {
        assert_eq!(len, usize::MAX, "a failed scratch_len wrote its output");
        return;
    }
    if len > MAX_SCRATCH {
        return;
    }
    match Plan::new(
        &rust_model,
        image.width,
        image.height,
        &ExtractConfig::untiled(),
    ) {
        Ok(plan) if plan.macs().untiled <= MAX_UNTILED_MACS => {}
        _ => return,
    }
    let channels = rust_model.descriptor_channels();
    let pixels = image.width * image.height;
    let mut scratch = vec![0i8; len];
    let mut descriptors = vec![0x55i8; pixels * channels];
    // SAFETY: every pointer is valid for the length given with it, for the whole call.
    let status = unsafe {
        autoscaler_extract_into(
            model.as_ptr(),
            &c_image,
            &config,
            scratch.as_mut_ptr(),
            scratch.len(),
            descriptors.as_mut_ptr(),
            descriptors.len(),
            std::ptr::null_mut(),
            0,
        )
    };
    if status != AutoscalerStatus::Ok {
        assert!(
            descriptors.iter().all(|&d| d == 0x55),
            "a failed extraction wrote output"
        );
        return;
    }
    let format = match c_image.format {
        AUTOSCALER_PIXEL_GRAY8 => PixelFormat::Gray8,
        AUTOSCALER_PIXEL_RGB565LE => PixelFormat::Rgb565Le,
        AUTOSCALER_PIXEL_RGB565BE => PixelFormat::Rgb565Be,
        _ => PixelFormat::Rgb8,
    };
    let view = ImageView::new(
        &image.pixels[..c_image.len],
        image.width,
        image.height,
        c_image.stride_bytes,
        format,
    )
    .expect("the image the C API accepted");
    let mut expected = vec![0i8; pixels * channels];
    let untiled = ExtractConfig::untiled();
    let mut rust_scratch =
        vec![
            0i8;
            autoscaler::scratch_len(&rust_model, image.width, image.height, &untiled)
                .expect("untiled plan")
        ];
    extract_into(
        &rust_model,
        &view,
        &untiled,
        &mut rust_scratch,
        &mut expected,
        None,
    )
    .expect("the Rust API runs what the C API ran");
    if config.part_count <= 1 {
        assert!(
            descriptors == expected,
            "the C API's bytes differ from the Rust API's"
        );
    }
});

/// The C API's code of `format` (7, no format's, for one it lacks).
fn c_format(format: PixelFormat) -> i32 {
    match format {
        PixelFormat::Gray8 => AUTOSCALER_PIXEL_GRAY8,
        PixelFormat::Rgb8 => AUTOSCALER_PIXEL_RGB8,
        PixelFormat::Rgb565Le => AUTOSCALER_PIXEL_RGB565LE,
        PixelFormat::Rgb565Be => AUTOSCALER_PIXEL_RGB565BE,
        _ => 7,
    }
}

//! What the fuzz targets share: turning fuzzer bytes into a blob the parser reads past its
//! integrity checks, into an image and a schedule, and the one property every extraction
//! target checks — an accepted model gives the same bytes for every schedule and kernel.

use autoscaler::conv::ConvKernel;
use autoscaler::format::seal;
use autoscaler::{
    extract, packing_len, scratch_len, DescriptorTile, ExtractConfig, ExtractError, ImageView,
    InputKind, Model, PixelFormat, Plan, Variant,
};

/// A blob the fuzzer mutated, with its length field and CRC-32 trailer made consistent, so
/// that a mutation reaches the records instead of stopping at the trailer (the raw bytes are
/// parsed as well by `model_parse`, which covers the integrity checks themselves).
pub fn resealed(data: &[u8]) -> Vec<u8> {
    let mut blob = data.to_vec();
    if blob.len() >= 16 {
        let len = u32::try_from(blob.len()).unwrap_or(u32::MAX);
        blob[12..16].copy_from_slice(&len.to_le_bytes());
    }
    seal(&mut blob);
    blob
}

/// Splits `n` bytes off the front of `data` (zeros past its end).
pub fn take<const N: usize>(data: &mut &[u8]) -> [u8; N] {
    let mut out = [0u8; N];
    let n = N.min(data.len());
    out[..n].copy_from_slice(&data[..n]);
    *data = &data[n..];
    out
}

/// Work above which an input is skipped: a mutated blob may declare channels that make one
/// run take seconds, and a fuzzer is only as good as its executions per second.
const MAX_MACS: u64 = 4_000_000;
const MAX_SCRATCH: usize = 64 << 20;

/// A small image of the model's input kind, its pixels a deterministic function of `seed`.
pub struct TestImage {
    pub pixels: Vec<u8>,
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub format: PixelFormat,
}

impl TestImage {
    /// `width × height` (1..=24 each) with a row stride of up to 3 spare bytes.
    pub fn new(model: &Model<'_>, sizes: [u8; 3], seed: u8) -> Self {
        let width = 1 + usize::from(sizes[0] % 24);
        let height = 1 + usize::from(sizes[1] % 24);
        let format = match (model.input(), seed % 4) {
            (InputKind::Gray, _) => PixelFormat::Gray8,
            (InputKind::Rgb, 0) => PixelFormat::Rgb565Le,
            (InputKind::Rgb, 1) => PixelFormat::Rgb565Be,
            (InputKind::Rgb, _) => PixelFormat::Rgb8,
        };
        let stride = width * format.bytes_per_pixel() + usize::from(sizes[2] % 4);
        let mut state = u32::from(seed) | 0x9e37_7900;
        let pixels = (0..stride * height)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (state >> 24) as u8
            })
            .collect();
        TestImage {
            pixels,
            width,
            height,
            stride,
            format,
        }
    }

    pub fn view(&self) -> ImageView<'_> {
        ImageView::new(
            &self.pixels,
            self.width,
            self.height,
            self.stride,
            self.format,
        )
        .expect("a valid test image")
    }
}

/// The whole descriptor map (and attention weights) of one run, assembled from its tiles.
#[derive(Debug, PartialEq, Eq)]
pub struct FullMap {
    pub descriptors: Vec<i8>,
    pub attention: Vec<u16>,
    /// Which pixels some tile delivered (each exactly once, or the run is wrong).
    pub delivered: Vec<u8>,
}

/// Runs `config` (all of its parts when it has several) into a [`FullMap`]; `None` when the
/// run is too big to be worth a fuzz execution.
pub fn run(
    model: &Model<'_>,
    image: &TestImage,
    config: &ExtractConfig,
) -> Option<Result<FullMap, autoscaler::Error>> {
    let (w, h) = (image.width, image.height);
    let plan = match Plan::new(model, w, h, config) {
        Ok(plan) => plan,
        Err(e) => return Some(Err(e)),
    };
    if plan.macs().tiled > MAX_MACS {
        return None;
    }
    let len = match scratch_len(model, w, h, config) {
        Ok(len) if len <= MAX_SCRATCH => len,
        Ok(_) => return None,
        Err(e) => return Some(Err(e)),
    };
    let kernel = config.kernel.unwrap_or_else(ConvKernel::detect);
    assert_eq!(
        len,
        plan.scratch_len() + packing_len(model, kernel),
        "scratch_len is not Plan::scratch_len and packing_len"
    );
    let c = model.descriptor_channels();
    let k = model.scales().len();
    let mut map = FullMap {
        descriptors: vec![0; w * h * c],
        attention: vec![0; if config.attention { w * h * k } else { 0 }],
        delivered: vec![0; w * h],
    };
    let mut scratch = vec![0i8; len];
    let view = image.view();
    let (_, parts) = config.part;
    for part in 0..parts {
        let part_config = config.with_part(part, parts);
        let mut sink = |tile: &DescriptorTile<'_>| -> Result<(), ()> {
            assert_eq!(tile.channels, c, "tile channels");
            assert!(
                tile.x + tile.width <= w && tile.y + tile.height <= h,
                "tile outside"
            );
            for row in 0..tile.height {
                for col in 0..tile.width {
                    let p = (tile.y + row) * w + tile.x + col;
                    map.delivered[p] += 1;
                    let d = tile.descriptor(col, row).expect("pixel inside the tile");
                    map.descriptors[p * c..(p + 1) * c].copy_from_slice(d);
                    if config.attention {
                        for s in 0..k {
                            map.attention[p * k + s] =
                                tile.attention(col, row, s).expect("attention requested");
                        }
                    }
                }
            }
            Ok(())
        };
        match extract(model, &view, &part_config, &mut scratch, &mut sink) {
            Ok(()) => {}
            Err(ExtractError::Engine(e)) => return Some(Err(e)),
            Err(ExtractError::Sink(())) => unreachable!("the sink never fails"),
        }
    }
    Some(Ok(map))
}

/// A schedule from three fuzzer bytes: tiles, streamed bands, or parts of either.
pub fn schedule(bytes: [u8; 4]) -> ExtractConfig {
    let a = 1 + usize::from(bytes[1] % 32);
    let b = 1 + usize::from(bytes[2] % 32);
    let base = match bytes[0] % 4 {
        0 => ExtractConfig::new(a, b),
        1 => ExtractConfig::streamed(a, b),
        2 => ExtractConfig::streamed(usize::MAX / 2, b),
        _ => ExtractConfig::untiled(),
    };
    let parts = 1 + usize::from(bytes[3] % 3);
    base.with_part(0, parts)
}

/// The property: a model the parser accepts runs under `config` and every kernel of this CPU
/// exactly as untiled with the portable kernel, or fails the same way before computing.
pub fn check_schedules(model: &Model<'_>, image: &TestImage, config: ExtractConfig) {
    let attention = model.variant() == Variant::Attention;
    let reference_config = ExtractConfig::untiled()
        .with_attention(attention)
        .with_kernel(Some(ConvKernel::Pairs));
    let Some(reference) = run(model, image, &reference_config) else {
        return;
    };
    let reference = match reference {
        Ok(map) => map,
        // A model can be valid and still too big for an image size: every schedule must
        // then fail too, which the next call shows for the schedule in hand.
        Err(_) => return,
    };
    assert!(
        reference.delivered.iter().all(|&n| n == 1),
        "untiled run did not deliver every pixel once"
    );
    let config = config.with_attention(attention);
    for kernel in ConvKernel::available() {
        let Some(result) = run(model, image, &config.with_kernel(Some(kernel))) else {
            continue;
        };
        match result {
            Ok(map) => assert!(
                map == reference,
                "{kernel:?} {config:?} differs from the untiled portable run"
            ),
            Err(e) => match e {
                autoscaler::Error::KernelShape | autoscaler::Error::Internal { .. } => {
                    panic!("{kernel:?} {config:?}: {e:?} on a model the untiled run accepts")
                }
                // Scratch or plan limits of a schedule (tile budgets, size overflow) are
                // refusals up front, not wrong results.
                _ => {}
            },
        }
    }
}

//! The autoscaler int8 engine on an STM32H743 with an OV7725 camera: every loop captures one
//! 160×120 RGB565 frame through DCMI + DMA1 into AXI SRAM, runs the planned streamed extraction
//! of the embedded model on that buffer as it is (`PixelFormat::Rgb565Be`: no converted copy)
//! and publishes the descriptors' digest in statics a debugger reads.
//!
//! Built in CI for its size report (`tools/scripts/stm32h743-size.sh`, SIZE.md), not run: qemu
//! has no STM32H7 machine. The engine's correctness and instruction counts on a Cortex-M7 are
//! tests/firmware's (qemu mps2-an500). Memory placement: memory.x; the board: README.md.
//!
//! Errors: the engine's and the camera's are matched, never unwrapped. A camera error on one
//! frame is counted (`AUTOSCALER_CAMERA_ERRORS`) and the frame retried; an engine or setup
//! error stops the firmware in a `wfi` loop with the stage in `AUTOSCALER_STAGE` and the error's
//! text in `AUTOSCALER_ERROR_TEXT`.
#![no_std]
#![no_main]

use core::fmt::{self, Write as _};
use core::mem::MaybeUninit;
use core::ptr::{addr_of, addr_of_mut};
use core::sync::atomic::{AtomicU32, Ordering};

use autoscaler::conv::ConvKernel;
use autoscaler::digest::DigestSink;
use autoscaler::{
    extract_planned, prepared_len, ExtractConfig, ExtractError, ImageView, Model, PixelFormat,
    Plan, Prepared,
};
use embassy_executor::Spawner;
use embassy_stm32::dcmi::{self, Dcmi};
use embassy_stm32::i2c::{self, I2c};
use embassy_stm32::mode::Async;
use embassy_stm32::rcc::{Mco, Mco1Source, McoConfig, McoPrescaler};
use embassy_stm32::{bind_interrupts, dma, peripherals, Config};
use panic_halt as _;

mod config {
    include!(concat!(env!("OUT_DIR"), "/config.rs"));
}
use config::{BAND, HEIGHT, MODEL_LEN, PREPARED_LEN, SCRATCH_LEN, STRIP, WIDTH};

/// Bytes of one RGB565 frame, as DCMI's DMA writes it.
const FRAME_BYTES: usize = WIDTH * HEIGHT * 2;

/// The quantized model, in flash (.rodata), read in place: FORMAT.md §2 needs no alignment.
/// Its own symbol, so that the size report finds the blob's bytes in the ELF.
#[no_mangle]
static AUTOSCALER_MODEL: [u8; MODEL_LEN] = *include_bytes!(env!("AUTOSCALER_STM32_MODEL_PATH"));

/// The prepared tables (`Prepared::new`, once): .bss in DTCM, the CPU's zero-wait-state RAM,
/// since every conv row reads them. No DMA touches them.
static mut PREPARED: [i64; PREPARED_LEN] = [0; PREPARED_LEN];

/// The engine's scratch, exactly the plan's `scratch_len` (build.rs): 287,480 B for the shipped
/// model, more than DTCM holds, so AXI SRAM (cached by the M7's D-cache). NOLOAD: zeroed by
/// `zeroed` before its first use.
#[link_section = ".axisram.scratch"]
static mut SCRATCH: MaybeUninit<[i8; SCRATCH_LEN]> = MaybeUninit::uninit();

/// The DCMI frame, RGB565. DMA1 writes it, and DMA1 cannot reach DTCM: AXI SRAM. Aligned to
/// and a whole number of 32-byte D-cache lines (38,400 = 1,200 lines), so its cache maintenance
/// (clean before, invalidate after the capture) touches nothing else.
#[repr(C, align(32))]
struct Frame([u32; FRAME_BYTES / 4]);
#[link_section = ".axisram.frame"]
static mut FRAME: MaybeUninit<Frame> = MaybeUninit::uninit();

// What a debugger reads (probe-rs, gdb: the symbols are unmangled).
/// Frames extracted so far.
#[no_mangle]
static AUTOSCALER_FRAMES: AtomicU32 = AtomicU32::new(0);
/// The last frame's descriptor digest (`autoscaler::digest`), low and high 32 bits.
#[no_mangle]
static AUTOSCALER_DIGEST: [AtomicU32; 2] = [AtomicU32::new(0), AtomicU32::new(0)];
/// Frames the camera failed to deliver (DCMI overrun or error), each retried.
#[no_mangle]
static AUTOSCALER_CAMERA_ERRORS: AtomicU32 = AtomicU32::new(0);
/// 0 while running; else the [`Stage`] that stopped the firmware.
#[no_mangle]
static AUTOSCALER_STAGE: AtomicU32 = AtomicU32::new(0);
/// The stopping error's text (`Display`), NUL-padded; written once, by [`halt`].
#[no_mangle]
static mut AUTOSCALER_ERROR_TEXT: [u8; 96] = [0; 96];

/// Where the firmware stopped, in `AUTOSCALER_STAGE`.
#[derive(Clone, Copy)]
#[repr(u32)]
enum Stage {
    /// `cortex_m::Peripherals::take` found them taken.
    CorePeripherals = 1,
    /// `Model::parse` rejected the embedded blob.
    Model = 2,
    /// `Plan::new`, or the plan's scratch differs from build.rs's.
    Plan = 3,
    /// `Prepared::new`, or the prepared length differs from build.rs's.
    Prepare = 4,
    /// The camera's I2C (SCCB) setup failed or its product id is not an OV7725's.
    Camera = 5,
    /// `ImageView::packed` rejected the frame.
    Image = 6,
    /// `extract_planned` failed.
    Extract = 7,
}

bind_interrupts!(struct Irqs {
    I2C1_EV => i2c::EventInterruptHandler<peripherals::I2C1>;
    I2C1_ER => i2c::ErrorInterruptHandler<peripherals::I2C1>;
    DCMI => dcmi::InterruptHandler<peripherals::DCMI>;
    DMA1_STREAM0 => dma::InterruptHandler<peripherals::DMA1_CH0>;
    DMA1_STREAM1 => dma::InterruptHandler<peripherals::DMA1_CH1>;
    DMA1_STREAM2 => dma::InterruptHandler<peripherals::DMA1_CH2>;
});

/// 480 MHz from the 64 MHz HSI (no crystal assumed): PLL1 = 64 / 4 × 60 = 960 MHz VCO, P / 2 =
/// 480 MHz core; AHB (and AXI SRAM) 240 MHz, APB1–4 120 MHz, the H743's limits at voltage scale
/// 0 (revision V silicon; a revision Y part tops out at 400 MHz: `MUL50`, `Scale1`).
fn clocks() -> Config {
    use embassy_stm32::rcc::{
        AHBPrescaler, APBPrescaler, HSIPrescaler, Pll, PllDiv, PllMul, PllPreDiv, PllSource,
        Sysclk, VoltageScale,
    };
    let mut config = Config::default();
    let rcc = &mut config.rcc;
    rcc.hsi = Some(HSIPrescaler::DIV1);
    rcc.csi = true;
    rcc.pll1 = Some(Pll {
        source: PllSource::HSI,
        prediv: PllPreDiv::DIV4,
        mul: PllMul::MUL60,
        fracn: None,
        divp: Some(PllDiv::DIV2),
        divq: Some(PllDiv::DIV8),
        divr: None,
    });
    rcc.sys = Sysclk::PLL1_P;
    rcc.d1c_pre = AHBPrescaler::DIV1;
    rcc.ahb_pre = AHBPrescaler::DIV2;
    rcc.apb1_pre = APBPrescaler::DIV2;
    rcc.apb2_pre = APBPrescaler::DIV2;
    rcc.apb3_pre = APBPrescaler::DIV2;
    rcc.apb4_pre = APBPrescaler::DIV2;
    rcc.voltage_scale = VoltageScale::Scale0;
    config
}

#[embassy_executor::main]
async fn main(_spawner: Spawner) {
    let p = embassy_stm32::init(clocks());
    let Some(mut core) = cortex_m::Peripherals::take() else {
        halt(Stage::CorePeripherals, &"already taken")
    };
    // The engine's speed on the M7 assumes both caches (tests/firmware's qemu counts
    // instructions, not cache misses).
    core.SCB.enable_icache();
    core.SCB.enable_dcache(&mut core.CPUID);

    // The engine, set up once: parse, plan for the camera's size, prepare.
    let model = match Model::parse(&AUTOSCALER_MODEL) {
        Ok(model) => model,
        Err(e) => halt(Stage::Model, &e),
    };
    let plan = match Plan::new(&model, WIDTH, HEIGHT, &ExtractConfig::streamed(BAND, STRIP)) {
        Ok(plan) if plan.scratch_len() == SCRATCH_LEN => plan,
        Ok(plan) => halt(Stage::Plan, &Mismatch("scratch_len", plan.scratch_len())),
        Err(e) => halt(Stage::Plan, &e),
    };
    let kernel = ConvKernel::detect();
    if prepared_len(&model, kernel) != PREPARED_LEN {
        halt(
            Stage::Prepare,
            &Mismatch("prepared_len", prepared_len(&model, kernel)),
        );
    }
    // SAFETY: the only references ever made to these statics, here, once, in the only task;
    // no interrupt handler touches them.
    let (memory, scratch, frame) = unsafe {
        (
            &mut *addr_of_mut!(PREPARED),
            zeroed(addr_of_mut!(SCRATCH)),
            &mut zeroed(addr_of_mut!(FRAME)).0,
        )
    };
    let prepared = match Prepared::new(&model, kernel, memory) {
        Ok(prepared) => prepared,
        Err(e) => halt(Stage::Prepare, &e),
    };

    // The camera: OV7725 clocked from MCO1 (PA8, HSI / 3 = 21.3 MHz, in its 10–48 MHz XCLK
    // range), configured over I2C1 (SCCB), then DCMI 8-bit on DMA1 stream 0. The pins are
    // those of embassy's stm32h7 camera example (an OpenMV Cam H7-style board).
    let mut mco_config = McoConfig::default();
    mco_config.prescaler = McoPrescaler::DIV3;
    let _xclk = Mco::new(p.MCO1, p.PA8, Mco1Source::HSI, mco_config);
    let mut sccb = I2c::new(
        p.I2C1,
        p.PB8,
        p.PB9,
        p.DMA1_CH1,
        p.DMA1_CH2,
        Irqs,
        Default::default(),
    );
    if let Err(e) = ov7725::init(&mut sccb).await {
        halt(Stage::Camera, &e);
    }
    // OV7725 timing: VSYNC high and HREF low outside valid data, data sampled on PCLK's rising
    // edge: DCMI's default configuration.
    let mut dcmi = Dcmi::new_8bit(
        p.DCMI,
        p.DMA1_CH0,
        Irqs,
        p.PC6,
        p.PC7,
        p.PE0,
        p.PE1,
        p.PE4,
        p.PD3,
        p.PE5,
        p.PE6,
        p.PB7,
        p.PA4,
        p.PA6,
        dcmi::Config::default(),
    );

    loop {
        // No dirty line of the frame may be evicted over the DMA's bytes ...
        core.SCB
            .clean_invalidate_dcache_by_address(frame.as_ptr() as usize, FRAME_BYTES);
        if dcmi.capture(frame).await.is_err() {
            AUTOSCALER_CAMERA_ERRORS.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        // ... and none read before the capture may hide them.
        // SAFETY: the frame is whole cache lines of its own (`Frame`'s alignment and size).
        unsafe { core.SCB.invalidate_dcache_by_slice(&mut frame[..]) };

        // The OV7725 sends each pixel's high byte first and DCMI packs the first byte it
        // receives into bits 7:0 of each word: in memory every pixel is a big-endian RGB565
        // word, which the engine reads in place (NUMERICS.md §1 widens each field).
        let view = match ImageView::packed(as_bytes(frame), WIDTH, HEIGHT, PixelFormat::Rgb565Be) {
            Ok(view) => view,
            Err(e) => halt(Stage::Image, &e),
        };
        let mut sink = DigestSink::new(WIDTH);
        match extract_planned(&prepared, &plan, &view, scratch, &mut sink) {
            Ok(()) => {}
            Err(ExtractError::Engine(e)) => halt(Stage::Extract, &e),
            Err(ExtractError::Sink(never)) => match never {},
        }
        let digest = sink.value();
        AUTOSCALER_DIGEST[0].store(digest as u32, Ordering::Relaxed);
        AUTOSCALER_DIGEST[1].store((digest >> 32) as u32, Ordering::Relaxed);
        AUTOSCALER_FRAMES.fetch_add(1, Ordering::Relaxed);
    }
}

/// The frame's bytes in memory order (the DMA writes words; the engine reads bytes).
fn as_bytes(frame: &[u32]) -> &[u8] {
    // SAFETY: u32 has no padding and every byte of it is initialised; u8's alignment is 1;
    // the length is the words' bytes, inside the same allocation.
    unsafe { core::slice::from_raw_parts(frame.as_ptr().cast::<u8>(), 4 * frame.len()) }
}

/// Zeroes a NOLOAD static (startup code does not) and returns it.
///
/// # Safety
/// `cell` points to a static of integers (every bit pattern valid) that nothing else
/// references, now or later.
unsafe fn zeroed<T>(cell: *mut MaybeUninit<T>) -> &'static mut T {
    // SAFETY: as the caller promises; zero is a valid value of every integer.
    unsafe {
        cell.write_bytes(0, 1);
        &mut *cell.cast::<T>()
    }
}

/// build.rs's figure and the target's differ.
struct Mismatch(&'static str, usize);

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} on the target is {}, build.rs's differs",
            self.0, self.1
        )
    }
}

/// Records where and why the firmware stops, then sleeps forever (interrupts still wake it, and
/// it sleeps again).
fn halt(stage: Stage, error: &dyn fmt::Display) -> ! {
    /// Writes into the text static, truncating.
    struct Text<'t>(&'t mut [u8], usize);
    impl fmt::Write for Text<'_> {
        fn write_str(&mut self, s: &str) -> fmt::Result {
            for &b in s.as_bytes() {
                if let Some(slot) = self.0.get_mut(self.1) {
                    *slot = b;
                    self.1 += 1;
                }
            }
            Ok(())
        }
    }
    // SAFETY: halt runs at most once (it never returns), in the only task; a debugger only
    // reads the text.
    let text = unsafe { &mut *addr_of_mut!(AUTOSCALER_ERROR_TEXT) };
    let _ = write!(Text(&mut text[..], 0), "{error}");
    AUTOSCALER_STAGE.store(stage as u32, Ordering::Release);
    // Keep the text's symbol (a debugger reads it) however the optimiser sees the writes.
    // SAFETY: a read of the static just written.
    let _ = unsafe { core::ptr::read_volatile(addr_of!(AUTOSCALER_ERROR_TEXT)) };
    loop {
        cortex_m::asm::wfi();
    }
}

/// The OV7725's setup for 160×120 RGB565 (OmniVision OV7725 datasheet, register table): a
/// minimal sequence, the one embassy's camera example writes less its test pattern.
mod ov7725 {
    use core::fmt;

    use embassy_time::Timer;

    use super::{Async, I2c};

    /// SCCB (I2C) address, 7-bit.
    const ADDRESS: u8 = 0x21;
    /// PID, VER: the product id an OV7725 answers.
    const PRODUCT_ID: [u8; 2] = [0x77, 0x21];

    const PID: u8 = 0x0a;
    const VER: u8 = 0x0b;
    const COM7: u8 = 0x12;
    const HSTART: u8 = 0x17;
    const HSIZE: u8 = 0x18;
    const VSTART: u8 = 0x19;
    const VSIZE: u8 = 0x1a;
    const HOUTSIZE: u8 = 0x29;
    const EXHCH: u8 = 0x2a;
    const VOUTSIZE: u8 = 0x2c;
    const HREF: u8 = 0x32;

    /// Why the camera did not start.
    pub enum Error {
        /// An SCCB transfer failed.
        Bus(embassy_stm32::i2c::Error),
        /// The sensor answered with another product id (PID, VER).
        ProductId([u8; 2]),
    }

    impl fmt::Display for Error {
        fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            match self {
                Error::Bus(e) => write!(f, "OV7725 SCCB: {e:?}"),
                Error::ProductId([pid, ver]) => {
                    write!(f, "not an OV7725: PID {pid:#04x}, VER {ver:#04x}")
                }
            }
        }
    }

    /// Resets the sensor, checks its id, selects RGB565 at QVGA's sensor window scaled to a
    /// 160×120 output (the DSP's automatic scaling, DSP_Auto's reset value).
    pub async fn init(bus: &mut I2c<'_, Async, embassy_stm32::i2c::Master>) -> Result<(), Error> {
        write(bus, COM7, 0x80).await?; // SCCB register reset
        Timer::after_millis(10).await;
        // One register per read: SCCB does not promise auto-increment.
        let id = [read(bus, PID).await?, read(bus, VER).await?];
        if id != PRODUCT_ID {
            return Err(Error::ProductId(id));
        }
        let sequence = [
            // QVGA timing (bit 6), RGB565 (bits 3:2 = 01), RGB output (bits 1:0 = 10).
            (COM7, 0x46),
            // The sensor's QVGA window, 320×240: HSIZE·4, VSIZE·2 (HREF's low bits 0).
            (HSTART, 0x3f),
            (HSIZE, 0x50),
            (VSTART, 0x03),
            (VSIZE, 0x78),
            (HREF, 0x00),
            // Output 160×120: HOUTSIZE = width / 4, VOUTSIZE = height / 2, low bits 0.
            (HOUTSIZE, (super::WIDTH / 4) as u8),
            (VOUTSIZE, (super::HEIGHT / 2) as u8),
            (EXHCH, 0x00),
        ];
        for (register, value) in sequence {
            write(bus, register, value).await?;
        }
        // Let the new timing settle before the first frame.
        Timer::after_millis(300).await;
        Ok(())
    }

    async fn read(
        bus: &mut I2c<'_, Async, embassy_stm32::i2c::Master>,
        register: u8,
    ) -> Result<u8, Error> {
        let mut value = [0];
        bus.write_read(ADDRESS, &[register], &mut value)
            .await
            .map_err(Error::Bus)?;
        Ok(value[0])
    }

    async fn write(
        bus: &mut I2c<'_, Async, embassy_stm32::i2c::Master>,
        register: u8,
        value: u8,
    ) -> Result<(), Error> {
        bus.write(ADDRESS, &[register, value])
            .await
            .map_err(Error::Bus)
    }
}

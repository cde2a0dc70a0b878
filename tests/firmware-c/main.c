/* C firmware for qemu's mps2-an500 (Cortex-M7) and mps2-an386 (Cortex-M4): the autoscaler
 * engine through its C API (capi/include/autoscaler.h, libautoscaler_c.a), as a firmware
 * engineer would link it into a C code base. The model blob and the test image are linked into
 * flash with .incbin; every buffer is static, sized on the host by the same library
 * (gen_config.c: autoscaler_scratch_len, autoscaler_prepared_len); the descriptors are hashed
 * as they stream out (no output buffer). Reports over semihosting, one "key: value" a line,
 * the same keys as the Rust firmware (tests/firmware/src/main.rs). Built and run by
 * tests/firmware-c/run.sh.
 *
 * Exit status (qemu's, through semihosting): 0 after a complete run, 1 after any failure. */
#include <stddef.h>
#include <stdint.h>

#include "autoscaler.h"
#include "config.h" /* generated on the host: FW_WIDTH, FW_HEIGHT, FW_FORMAT, FW_TILE,
                       FW_SCRATCH_LEN, FW_PREPARED_LEN */

/* ---- the model and the image, in flash ---------------------------------------------- */

/* FW_MODEL_PATH and FW_IMAGE_PATH are string literals given on the compiler's command line. */
__asm__(".section .rodata.model,\"a\",%progbits\n"
        ".balign 4\n"
        ".global fw_model\n"
        "fw_model:\n"
        ".incbin \"" FW_MODEL_PATH "\"\n"
        ".global fw_model_end\n"
        "fw_model_end:\n"
        ".section .rodata.image,\"a\",%progbits\n"
        ".balign 4\n"
        ".global fw_image\n"
        "fw_image:\n"
        ".incbin \"" FW_IMAGE_PATH "\"\n"
        ".global fw_image_end\n"
        "fw_image_end:\n"
        ".text\n");
extern const uint8_t fw_model[], fw_model_end[];
extern const uint8_t fw_image[], fw_image_end[];

/* ---- RAM ---------------------------------------------------------------------------- */

static autoscaler_model model;
static autoscaler_prepared prepared;
static autoscaler_plan plan;
/* The engine's scratch: exactly autoscaler_scratch_len bytes for this model, image and tile. */
static int8_t scratch[FW_SCRATCH_LEN];
/* What the Cortex-M kernel prepares of the conv layers (output-stage constants, residual
 * tables; no weights, which it reads from the blob in flash): autoscaler_prepared_len bytes,
 * 8-aligned. */
static uint64_t prepared_memory[FW_PREPARED_LEN / 8];

/* ---- semihosting (qemu -semihosting-config enable=on) ------------------------------- */

#define SYS_WRITE0 0x04
#define SYS_EXIT 0x18
#define ADP_STOPPED_APPLICATION_EXIT 0x20026
#define ADP_STOPPED_RUN_TIME_ERROR 0x20023

static int semihost(int op, const void *arg) {
    register int r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

static void put(const char *s) { semihost(SYS_WRITE0, s); }

static void put_u64(uint64_t v) {
    char buf[21];
    char *p = buf + sizeof buf - 1;
    *p = 0;
    do {
        *--p = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    put(p);
}

static void put_hex64(uint64_t v) {
    char buf[17];
    for (int i = 15; i >= 0; i--, v >>= 4) buf[i] = "0123456789abcdef"[v & 15];
    buf[16] = 0;
    put(buf);
}

static void field_u64(const char *key, uint64_t v) {
    put(key);
    put(": ");
    put_u64(v);
    put("\n");
}

static void __attribute__((noreturn)) halt(int ok) {
    semihost(SYS_EXIT, (const void *)(uintptr_t)(ok ? ADP_STOPPED_APPLICATION_EXIT
                                                    : ADP_STOPPED_RUN_TIME_ERROR));
    for (;;) {
    }
}

/* Stops with the status's name unless it is AUTOSCALER_STATUS_OK. */
static void check(const char *what, autoscaler_status status) {
    if (status == AUTOSCALER_STATUS_OK) return;
    put("error: ");
    put(what);
    put(": ");
    put(autoscaler_status_name(status));
    put("\n");
    halt(0);
}

/* ---- CMSDK APB timer 0: instructions under qemu -icount shift=0 ------------------- */

#define TIMER0_CTRL (*(volatile uint32_t *)0x40000000u)
#define TIMER0_VALUE (*(volatile uint32_t *)0x40000004u)
#define TIMER0_RELOAD (*(volatile uint32_t *)0x40000008u)
/* One instruction is 1 ns of virtual time; the timer counts the 25 MHz clock: 40 a tick. */
#define INSTRUCTIONS_PER_TICK 40u

static void timer_start(void) {
    TIMER0_CTRL = 0;
    TIMER0_RELOAD = 0xFFFFFFFFu;
    TIMER0_VALUE = 0xFFFFFFFFu;
    TIMER0_CTRL = 1; /* enable, internal clock, no interrupt */
}

static inline uint32_t timer_now(void) { return TIMER0_VALUE; } /* counts down */

/* ---- stack high-water mark, by painting --------------------------------------------- */

extern uint32_t _ebss, _estack;
#define PAINT 0xDEADC0DEu

static void __attribute__((noinline)) paint_stack(void) {
    uint32_t *sp;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (uint32_t *p = &_ebss; p < sp - 16; p++) *p = PAINT;
}

static uint32_t stack_high_water(void) {
    uint32_t *p = &_ebss;
    while (p < &_estack && *p == PAINT) p++;
    return (uint32_t)((uintptr_t)&_estack - (uintptr_t)p);
}

/* ---- the digest sink, timed: its instructions are the test's, not the engine's ---- */

typedef struct {
    autoscaler_digest digest;
    uint32_t ticks;
} timed_sink;

static int32_t digest_tile(void *user, const autoscaler_tile *tile) {
    timed_sink *sink = user;
    uint32_t t0 = timer_now();
    int32_t status = autoscaler_digest_sink(&sink->digest, tile);
    sink->ticks += t0 - timer_now();
    return status;
}

/* ---- the run ------------------------------------------------------------------------ */

int main(void) {
    if (autoscaler_abi_version() != AUTOSCALER_ABI_VERSION) {
        put("error: the library's ABI version is not this header's\n");
        halt(0);
    }
    timer_start();
    size_t model_len = (size_t)(fw_model_end - fw_model);
    size_t image_len = (size_t)(fw_image_end - fw_image);

    uint32_t t0 = timer_now();
    check("model", autoscaler_model_parse(&model, fw_model, model_len));
    uint32_t parse_ticks = t0 - timer_now();

    autoscaler_config config = autoscaler_config_tiles(FW_TILE, FW_TILE);
    t0 = timer_now();
    check("plan", autoscaler_plan_new(&plan, &model, FW_WIDTH, FW_HEIGHT, &config));
    uint32_t plan_ticks = t0 - timer_now();

    /* The host sized the static buffers with the same library; the target must agree. */
    autoscaler_plan_info plan_info;
    check("plan info", autoscaler_plan_get_info(&plan, &plan_info));
    size_t prepared_len = 0;
    check("prepared_len", autoscaler_prepared_len(&model, AUTOSCALER_KERNEL_DETECT, &prepared_len));
    if (plan_info.scratch_len != FW_SCRATCH_LEN || prepared_len != FW_PREPARED_LEN) {
        put("error: scratch_len or prepared_len on the target differs from the host's\n");
        halt(0);
    }

    t0 = timer_now();
    check("prepare", autoscaler_prepare(&prepared, &model, AUTOSCALER_KERNEL_DETECT,
                                        prepared_memory, sizeof prepared_memory));
    uint32_t prepare_ticks = t0 - timer_now();

    autoscaler_image image = {
        .pixels = fw_image,
        .len = image_len,
        .width = FW_WIDTH,
        .height = FW_HEIGHT,
        .stride_bytes = FW_WIDTH * (FW_FORMAT == AUTOSCALER_PIXEL_RGB8 ? 3 : 1),
        .format = FW_FORMAT,
    };
    timed_sink sink = {.ticks = 0};
    check("digest", autoscaler_digest_init(&sink.digest, FW_WIDTH));

    paint_stack();
    t0 = timer_now();
    autoscaler_status status = autoscaler_extract_planned(&prepared, &plan, &image, scratch,
                                                          sizeof scratch, digest_tile, &sink);
    uint32_t ticks = t0 - timer_now();
    uint32_t high_water = stack_high_water();
    check("extract", status);

    autoscaler_model_info info;
    check("model info", autoscaler_model_get_info(&model, &info));
    char identity[AUTOSCALER_MODEL_DIGEST_LEN];
    check("model digest", autoscaler_model_digest(&model, identity, sizeof identity));

    put("digest: ");
    put_hex64(sink.digest.value);
    put("\n");
    field_u64("pixels", sink.digest.pixels);
    put("model: ");
    put(identity);
    put(" (");
    put(info.name);
    put(")\n");
    field_u64("model_bytes", model_len);
    field_u64("image_bytes", image_len);
    field_u64("descriptor_channels", info.descriptor_channels);
    field_u64("tiles", (uint64_t)plan_info.tiles_x * plan_info.tiles_y);
    field_u64("scratch_bytes", sizeof scratch);
    field_u64("prepared_bytes", sizeof prepared_memory);
    field_u64("stack_high_water", high_water);
    field_u64("instructions", (uint64_t)ticks * INSTRUCTIONS_PER_TICK);
    field_u64("sink_instructions", (uint64_t)sink.ticks * INSTRUCTIONS_PER_TICK);
    field_u64("parse_instructions", (uint64_t)parse_ticks * INSTRUCTIONS_PER_TICK);
    field_u64("prepare_instructions", (uint64_t)prepare_ticks * INSTRUCTIONS_PER_TICK);
    field_u64("plan_instructions", (uint64_t)plan_ticks * INSTRUCTIONS_PER_TICK);
    field_u64("macs", plan_info.macs);
    field_u64("macs_untiled", plan_info.macs_untiled);
    halt(1);
}

/* ---- start-up ----------------------------------------------------------------------- */

extern uint32_t _sidata, _sdata, _edata, _sbss;

void Reset_Handler(void) {
    /* The FPU first: the library is built for the hard-float ABI (thumbv7em-none-eabihf). */
    volatile uint32_t *cpacr = (volatile uint32_t *)0xE000ED88u;
    *cpacr |= 0xFu << 20; /* CP10 and CP11: full access */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    for (uint32_t *src = &_sidata, *dst = &_sdata; dst < &_edata;) *dst++ = *src++;
    for (uint32_t *dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    main();
    halt(0);
}

static void Fault_Handler(void) {
    put("error: fault\n");
    halt(0);
}

/* Initial stack pointer, then reset, NMI, HardFault, MemManage, BusFault, UsageFault. */
__attribute__((section(".isr_vector"), used)) static void (*const vectors[])(void) = {
    (void (*)(void))(uintptr_t)&_estack,
    Reset_Handler,
    Fault_Handler,
    Fault_Handler,
    Fault_Handler,
    Fault_Handler,
    Fault_Handler,
};

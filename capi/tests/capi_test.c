/* The C API from C, on the host: every function of autoscaler.h, its error paths (NULL
 * pointers, a scratch one byte short, a truncated or corrupt model, a stride shorter than a
 * row, misaligned memory, objects never set up, a callback that stops), that a failing call
 * writes nothing, and that every extraction path gives the descriptor digest the Rust API
 * gives for the same model and image (passed in by tools/scripts/capi-test.sh, which builds
 * this with -fsanitize=address,undefined).
 *
 *   capi_test MODEL.asq PIXELS.raw WIDTH HEIGHT RUST_DIGEST SHA256
 *
 * PIXELS.raw: the packed pixels the Rust example read (examples/digest.rs --pixels);
 * RUST_DIGEST: its 16 hex digits; SHA256: the blob's `sha256:...` identity.
 * Also: attention weights into a buffer, two threads extracting with one model and plan, and
 * resealed corruptions of the blob's header and tables (each parse fails with
 * AUTOSCALER_STATUS_MODEL, or succeeds and then every call returns a status, never INTERNAL).
 * Ends with the line "N passed, N failed"; exit status 0 only when none failed. */
#define _POSIX_C_SOURCE 200809L
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "autoscaler.h"

static int passed, failed;

#define CHECK(cond)                                                                          \
    do {                                                                                     \
        if (cond) {                                                                          \
            passed++;                                                                        \
        } else {                                                                             \
            failed++;                                                                        \
            fprintf(stderr, "FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);                  \
        }                                                                                    \
    } while (0)

/* A call that must return `want`. */
#define EXPECT(call, want)                                                                   \
    do {                                                                                     \
        int32_t got_ = (call);                                                               \
        if (got_ == (want)) {                                                                \
            passed++;                                                                        \
        } else {                                                                             \
            failed++;                                                                        \
            fprintf(stderr, "FAIL %s:%d: %s returned %d (%s), expected %s\n", __FILE__,      \
                    __LINE__, #call, (int)got_, autoscaler_status_name(got_), #want);        \
        }                                                                                    \
    } while (0)

static uint8_t *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        perror(path);
        exit(2);
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    uint8_t *buf = malloc(n > 0 ? (size_t)n : 1);
    if (!buf || fread(buf, 1, (size_t)n, f) != (size_t)n) {
        fprintf(stderr, "cannot read %s\n", path);
        exit(2);
    }
    fclose(f);
    *len = (size_t)n;
    return buf;
}

/* Whether every byte of `buf` is `value`. */
static int all_bytes(const void *buf, size_t len, uint8_t value) {
    const uint8_t *p = buf;
    for (size_t i = 0; i < len; i++)
        if (p[i] != value) return 0;
    return 1;
}

/* A sink that counts tiles and digests them, optionally stopping after `stop_after`. */
typedef struct {
    autoscaler_digest digest;
    size_t tiles;
    size_t stop_after; /* 0: never */
} counting_sink;

static int32_t count_tiles(void *user, const autoscaler_tile *tile) {
    counting_sink *s = user;
    s->tiles++;
    if (s->stop_after && s->tiles >= s->stop_after) return 42;
    return autoscaler_digest_sink(&s->digest, tile);
}

static int32_t never_called(void *user, const autoscaler_tile *tile) {
    (void)tile;
    (*(int *)user)++;
    return 0;
}

/* CRC-32 (zlib's), to reseal a corrupted blob so that the parser's other checks see it. */
static uint32_t crc32(const uint8_t *p, size_t n) {
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        c ^= p[i];
        for (int k = 0; k < 8; k++) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
    }
    return ~c;
}

static void seal(uint8_t *blob, size_t len) {
    uint32_t c = crc32(blob, len - 4);
    for (int i = 0; i < 4; i++) blob[len - 4 + i] = (uint8_t)(c >> (8 * i));
}

/* Objects are large: static, as firmware would keep them. */
static autoscaler_model model, zeroed_model, other_model;
static autoscaler_prepared prepared, zeroed_prepared;
static autoscaler_plan plan, other_plan, zeroed_plan;
static autoscaler_model fuzz_model;
static autoscaler_plan fuzz_plan;

/* One thread's extraction: the shared prepared model and plan, its own scratch and digest. */
typedef struct {
    const autoscaler_image *image;
    int8_t *scratch;
    size_t scratch_len;
    autoscaler_digest digest;
    int32_t status;
} job;

static void *run_job(void *arg) {
    job *j = arg;
    autoscaler_digest_init(&j->digest, j->image->width);
    for (int frame = 0; frame < 3 && j->status == AUTOSCALER_STATUS_OK; frame++) {
        autoscaler_digest_init(&j->digest, j->image->width);
        j->status = autoscaler_extract_planned(&prepared, &plan, j->image, j->scratch, j->scratch_len,
                                               autoscaler_digest_sink, &j->digest);
    }
    return NULL;
}

/* Whether `s` is one of the engine's status codes other than INTERNAL. */
static int engine_status(int32_t s) { return s >= AUTOSCALER_STATUS_OK && s < AUTOSCALER_STATUS_INTERNAL; }

int main(int argc, char **argv) {
    if (argc != 7) {
        fprintf(stderr, "usage: capi_test MODEL.asq PIXELS.raw WIDTH HEIGHT RUST_DIGEST SHA256\n");
        return 2;
    }
    size_t blob_len, pixels_len;
    uint8_t *blob = read_file(argv[1], &blob_len);
    uint8_t *pixels = read_file(argv[2], &pixels_len);
    size_t width = strtoul(argv[3], NULL, 10), height = strtoul(argv[4], NULL, 10);
    uint64_t rust_digest = strtoull(argv[5], NULL, 16);
    const char *sha = argv[6];

    /* --- versions and names -------------------------------------------------------- */
    CHECK(autoscaler_abi_version() == AUTOSCALER_ABI_VERSION);
    CHECK(autoscaler_version() != NULL && strlen(autoscaler_version()) > 0);
    int32_t codes[] = {AUTOSCALER_STATUS_OK,       AUTOSCALER_STATUS_MODEL,
                       AUTOSCALER_STATUS_IMAGE,    AUTOSCALER_STATUS_CONFIG,
                       AUTOSCALER_STATUS_BUFFER,   AUTOSCALER_STATUS_OVERFLOW,
                       AUTOSCALER_STATUS_INTERNAL, AUTOSCALER_STATUS_NULL_POINTER,
                       AUTOSCALER_STATUS_MISALIGNED, AUTOSCALER_STATUS_BAD_HANDLE,
                       AUTOSCALER_STATUS_SINK,     AUTOSCALER_STATUS_UNKNOWN};
    const char *unknown = autoscaler_status_name(-5);
    CHECK(strcmp(unknown, "not an autoscaler status code") == 0);
    CHECK(strcmp(autoscaler_status_name(AUTOSCALER_STATUS_OK), "ok") == 0);
    for (size_t i = 0; i < sizeof codes / sizeof codes[0]; i++) {
        const char *name = autoscaler_status_name(codes[i]);
        CHECK(name != NULL && strlen(name) > 0 && strcmp(name, unknown) != 0);
    }
    /* The documented numbers are the ABI. */
    CHECK(AUTOSCALER_STATUS_MODEL == 1 && AUTOSCALER_STATUS_INTERNAL == 6);
    CHECK(AUTOSCALER_STATUS_NULL_POINTER == 16 && AUTOSCALER_STATUS_SINK == 19);

    /* --- parse ----------------------------------------------------------------------- */
    EXPECT(autoscaler_model_parse(NULL, blob, blob_len), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_model_parse(&model, NULL, blob_len), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_model_parse(&model, blob, 0), AUTOSCALER_STATUS_MODEL);
    EXPECT(autoscaler_model_parse(&model, blob, 63), AUTOSCALER_STATUS_MODEL);
    EXPECT(autoscaler_model_parse(&model, blob, blob_len - 1), AUTOSCALER_STATUS_MODEL);
    uint8_t *corrupt = malloc(blob_len);
    memcpy(corrupt, blob, blob_len);
    corrupt[blob_len / 2] ^= 0x10; /* a weight bit: only the CRC-32 sees it */
    EXPECT(autoscaler_model_parse(&model, corrupt, blob_len), AUTOSCALER_STATUS_MODEL);
    memcpy(corrupt, blob, blob_len);
    corrupt[0] = 'X'; /* the magic */
    EXPECT(autoscaler_model_parse(&model, corrupt, blob_len), AUTOSCALER_STATUS_MODEL);
    /* Failed parses wrote nothing: the storage is still all zero, not a model. */
    CHECK(all_bytes(&model, sizeof model, 0));
    autoscaler_model_info info;
    EXPECT(autoscaler_model_get_info(&model, &info), AUTOSCALER_STATUS_BAD_HANDLE);

    /* The blob is read in place at any alignment: parse a copy at an odd address. */
    uint8_t *odd = malloc(blob_len + 1);
    memcpy(odd + 1, blob, blob_len);
    EXPECT(autoscaler_model_parse(&other_model, odd + 1, blob_len), AUTOSCALER_STATUS_OK);

    EXPECT(autoscaler_model_parse(&model, blob, blob_len), AUTOSCALER_STATUS_OK);
    /* A failed parse into a set-up model leaves it as it was. */
    memcpy(corrupt, blob, blob_len);
    corrupt[blob_len - 1] ^= 1;
    EXPECT(autoscaler_model_parse(&model, corrupt, blob_len), AUTOSCALER_STATUS_MODEL);

    /* --- facts ----------------------------------------------------------------------- */
    EXPECT(autoscaler_model_get_info(NULL, &info), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_model_get_info(&model, NULL), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_model_get_info(&zeroed_model, &info), AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_model_get_info(&model, &info), AUTOSCALER_STATUS_OK);
    CHECK(info.blob_len == blob_len);
    CHECK(info.blob_crc32 == ((uint32_t)blob[blob_len - 4] | (uint32_t)blob[blob_len - 3] << 8 |
                              (uint32_t)blob[blob_len - 2] << 16 |
                              (uint32_t)blob[blob_len - 1] << 24));
    CHECK(info.format_version == 1 || info.format_version == 2);
    CHECK((info.variant == AUTOSCALER_VARIANT_SINGLE && strcmp(info.name, "single") == 0) ||
          (info.variant == AUTOSCALER_VARIANT_CONCAT && strcmp(info.name, "concat") == 0) ||
          (info.variant == AUTOSCALER_VARIANT_ATTENTION && strcmp(info.name, "attention") == 0));
    CHECK(info.input_format == AUTOSCALER_PIXEL_RGB8 || info.input_format == AUTOSCALER_PIXEL_GRAY8);
    CHECK(pixels_len == width * height * (size_t)info.input_format);
    CHECK(info.channels > 0 && info.descriptor_channels >= info.channels);
    CHECK(info.scales >= 1 && info.scales <= 4 && info.layers > 0);
    CHECK(info.descriptor_scale > 0.0f);
    CHECK(!info.normalized || info.descriptor_scale == 1.0f / 127.0f);
    autoscaler_model_info other_info;
    EXPECT(autoscaler_model_get_info(&other_model, &other_info), AUTOSCALER_STATUS_OK);
    CHECK(other_info.blob_crc32 == info.blob_crc32 && other_info.layers == info.layers);

    char digest_text[AUTOSCALER_MODEL_DIGEST_LEN + 8];
    memset(digest_text, '#', sizeof digest_text);
    EXPECT(autoscaler_model_digest(&model, digest_text, AUTOSCALER_MODEL_DIGEST_LEN - 1),
           AUTOSCALER_STATUS_BUFFER);
    CHECK(all_bytes(digest_text, sizeof digest_text, '#'));
    EXPECT(autoscaler_model_digest(&model, NULL, 100), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_model_digest(&zeroed_model, digest_text, sizeof digest_text),
           AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_model_digest(&model, digest_text, sizeof digest_text), AUTOSCALER_STATUS_OK);
    CHECK(strlen(digest_text) == AUTOSCALER_MODEL_DIGEST_LEN - 1);
    CHECK(strcmp(digest_text, sha) == 0);
    CHECK(digest_text[AUTOSCALER_MODEL_DIGEST_LEN] == '#'); /* nothing past the NUL */

    /* --- configurations and scratch ------------------------------------------------ */
    autoscaler_config tiles = autoscaler_config_tiles(16, 16);
    CHECK(tiles.schedule == AUTOSCALER_SCHEDULE_TILES && tiles.kernel == AUTOSCALER_KERNEL_DETECT);
    CHECK(tiles.tile_width == 16 && tiles.tile_height == 16 && tiles.part_count == 1);
    autoscaler_config streamed = autoscaler_config_streamed(64, 1);
    CHECK(streamed.schedule == AUTOSCALER_SCHEDULE_ROWS && streamed.tile_width == 64);
    autoscaler_config untiled = autoscaler_config_tiles(16384, 16384);

    size_t scratch_len = 12345, len = 777;
    EXPECT(autoscaler_scratch_len(NULL, width, height, &tiles, &len), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_scratch_len(&model, width, height, NULL, &len), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_scratch_len(&model, width, height, &tiles, NULL), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_scratch_len(&zeroed_model, width, height, &tiles, &len), AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_scratch_len(&model, 0, height, &tiles, &len), AUTOSCALER_STATUS_IMAGE);
    EXPECT(autoscaler_scratch_len(&model, 16385, height, &tiles, &len), AUTOSCALER_STATUS_IMAGE);
    autoscaler_config bad = tiles;
    bad.tile_width = 0;
    EXPECT(autoscaler_scratch_len(&model, width, height, &bad, &len), AUTOSCALER_STATUS_CONFIG);
    bad = tiles;
    bad.schedule = 7;
    EXPECT(autoscaler_scratch_len(&model, width, height, &bad, &len), AUTOSCALER_STATUS_CONFIG);
    bad = tiles;
    bad.kernel = 9;
    EXPECT(autoscaler_scratch_len(&model, width, height, &bad, &len), AUTOSCALER_STATUS_CONFIG);
    bad = tiles;
    bad.part_index = 2;
    bad.part_count = 2;
    EXPECT(autoscaler_scratch_len(&model, width, height, &bad, &len), AUTOSCALER_STATUS_CONFIG);
    CHECK(len == 777); /* failures wrote nothing */
    autoscaler_config zero_parts = {.tile_width = 16, .tile_height = 16}; /* part_count 0: whole */
    EXPECT(autoscaler_scratch_len(&model, width, height, &zero_parts, &len), AUTOSCALER_STATUS_OK);
    EXPECT(autoscaler_scratch_len(&model, width, height, &tiles, &scratch_len), AUTOSCALER_STATUS_OK);
    CHECK(scratch_len > 0 && scratch_len == len);
    size_t untiled_len = 0, streamed_len = 0;
    EXPECT(autoscaler_scratch_len(&model, width, height, &untiled, &untiled_len), AUTOSCALER_STATUS_OK);
    EXPECT(autoscaler_scratch_len(&model, width, height, &streamed, &streamed_len), AUTOSCALER_STATUS_OK);
    CHECK(untiled_len >= scratch_len && streamed_len > 0);

    /* --- prepare --------------------------------------------------------------------- */
    size_t prepared_len = 0, block8_len = 99;
    EXPECT(autoscaler_prepared_len(&model, AUTOSCALER_KERNEL_PAIRS, NULL), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_prepared_len(&model, 9, &prepared_len), AUTOSCALER_STATUS_CONFIG);
    EXPECT(autoscaler_prepared_len(&model, AUTOSCALER_KERNEL_BLOCK8, &block8_len), AUTOSCALER_STATUS_OK);
    CHECK(block8_len == 0);
    EXPECT(autoscaler_prepared_len(&model, AUTOSCALER_KERNEL_PAIRS, &prepared_len), AUTOSCALER_STATUS_OK);
    CHECK(prepared_len > 0 && prepared_len % 8 == 0);
    uint64_t *memory = malloc(prepared_len + 16);
    EXPECT(autoscaler_prepare(NULL, &model, AUTOSCALER_KERNEL_PAIRS, memory, prepared_len),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_prepare(&prepared, &model, AUTOSCALER_KERNEL_PAIRS, NULL, prepared_len),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_prepare(&prepared, &model, AUTOSCALER_KERNEL_PAIRS, (char *)memory + 4,
                              prepared_len),
           AUTOSCALER_STATUS_MISALIGNED);
    memset(memory, 0xA5, prepared_len + 16);
    EXPECT(autoscaler_prepare(&prepared, &model, AUTOSCALER_KERNEL_PAIRS, memory, prepared_len - 1),
           AUTOSCALER_STATUS_BUFFER);
    CHECK(all_bytes(memory, prepared_len + 16, 0xA5));
    EXPECT(autoscaler_prepare(&prepared, &zeroed_model, AUTOSCALER_KERNEL_PAIRS, memory, prepared_len),
           AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_prepare(&prepared, &model, 9, memory, prepared_len), AUTOSCALER_STATUS_CONFIG);
    CHECK(all_bytes(&prepared, sizeof prepared, 0));
    EXPECT(autoscaler_prepare(&prepared, &model, AUTOSCALER_KERNEL_PAIRS, memory, prepared_len + 16),
           AUTOSCALER_STATUS_OK);
    CHECK(all_bytes((char *)memory + prepared_len, 16, 0xA5)); /* the rest untouched */

    /* --- plan ------------------------------------------------------------------------ */
    autoscaler_plan_info pinfo;
    EXPECT(autoscaler_plan_new(NULL, &model, width, height, &tiles), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_plan_new(&plan, &model, width, 0, &tiles), AUTOSCALER_STATUS_IMAGE);
    EXPECT(autoscaler_plan_new(&plan, &zeroed_model, width, height, &tiles), AUTOSCALER_STATUS_BAD_HANDLE);
    CHECK(all_bytes(&plan, sizeof plan, 0));
    EXPECT(autoscaler_plan_new(&plan, &model, width, height, &tiles), AUTOSCALER_STATUS_OK);
    EXPECT(autoscaler_plan_get_info(&plan, NULL), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_plan_get_info(&zeroed_plan, &pinfo), AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_plan_get_info(&plan, &pinfo), AUTOSCALER_STATUS_OK);
    /* The plan's scratch is the prepared runs'; autoscaler_scratch_len adds the unprepared
       runs' packing space for this CPU's vector kernel (0 where it packs nothing). */
    CHECK(pinfo.width == width && pinfo.height == height && pinfo.scratch_len <= scratch_len);
    CHECK(pinfo.tiles_x == (width + 15) / 16 && pinfo.tiles_y == (height + 15) / 16);
    CHECK(pinfo.macs >= pinfo.macs_untiled && pinfo.macs_untiled > 0);
    EXPECT(autoscaler_plan_new(&other_plan, &model, width - 1, height, &tiles), AUTOSCALER_STATUS_OK);

    /* --- images ---------------------------------------------------------------------- */
    size_t bpp = (size_t)info.input_format;
    autoscaler_image image = {pixels, pixels_len, width, height, width * bpp, info.input_format};
    autoscaler_image short_stride = image, short_buffer = image, wrong_format = image,
                     no_pixels = image, empty = image, bad_format = image;
    short_stride.stride_bytes = width * bpp - 1;
    short_buffer.len = pixels_len - 1;
    wrong_format.format = info.input_format == AUTOSCALER_PIXEL_RGB8 ? AUTOSCALER_PIXEL_GRAY8
                                                                     : AUTOSCALER_PIXEL_RGB8;
    no_pixels.pixels = NULL;
    empty.width = 0;
    bad_format.format = 2;

    /* Scratch with a guard band after it: nothing past scratch_len is ever written. */
    int8_t *scratch = malloc(untiled_len + 64);
    counting_sink sink;
    int calls = 0;

    /* --- extraction through the callback, unprepared ------------------------------- */
    memset(scratch, 0x5A, untiled_len + 64);
    EXPECT(autoscaler_extract(&model, &image, &tiles, scratch, scratch_len - 1, never_called, &calls),
           AUTOSCALER_STATUS_BUFFER);
    const autoscaler_image *bad_images[] = {&short_stride, &short_buffer, &wrong_format, &empty,
                                            &bad_format};
    for (size_t i = 0; i < sizeof bad_images / sizeof bad_images[0]; i++)
        EXPECT(autoscaler_extract(&model, bad_images[i], &tiles, scratch, scratch_len, never_called,
                                  &calls),
               AUTOSCALER_STATUS_IMAGE);
    EXPECT(autoscaler_extract(&model, &no_pixels, &tiles, scratch, scratch_len, never_called, &calls),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract(&model, &image, &tiles, scratch, scratch_len, NULL, &calls),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract(&model, &image, &tiles, NULL, scratch_len, never_called, &calls),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract(&model, NULL, &tiles, scratch, scratch_len, never_called, &calls),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract(&zeroed_model, &image, &tiles, scratch, scratch_len, never_called, &calls),
           AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_extract(&model, &image, &bad, scratch, scratch_len, never_called, &calls),
           AUTOSCALER_STATUS_CONFIG);
    CHECK(calls == 0);
    CHECK(all_bytes(scratch, untiled_len + 64, 0x5A)); /* no failure touched the scratch */

    memset(&sink, 0, sizeof sink);
    EXPECT(autoscaler_digest_init(&sink.digest, width), AUTOSCALER_STATUS_OK);
    EXPECT(autoscaler_extract(&model, &image, &tiles, scratch, scratch_len, count_tiles, &sink),
           AUTOSCALER_STATUS_OK);
    uint64_t c_digest = sink.digest.value;
    CHECK(c_digest == rust_digest);
    CHECK(sink.digest.pixels == (uint64_t)(width * height));
    CHECK(sink.tiles == pinfo.tiles_x * pinfo.tiles_y);
    CHECK(all_bytes(scratch + scratch_len, 64, 0x5A));

    /* The callback stops the run at its second tile. */
    memset(&sink, 0, sizeof sink);
    autoscaler_digest_init(&sink.digest, width);
    sink.stop_after = 2;
    EXPECT(autoscaler_extract(&model, &image, &tiles, scratch, scratch_len, count_tiles, &sink),
           AUTOSCALER_STATUS_SINK);
    CHECK(sink.tiles == 2);

    /* The engine's own digest sink as the callback, each kernel, and the streamed schedule. */
    int32_t kernels[] = {AUTOSCALER_KERNEL_DETECT, AUTOSCALER_KERNEL_BLOCK8, AUTOSCALER_KERNEL_PAIRS};
    for (size_t k = 0; k < 3; k++) {
        autoscaler_config c = tiles;
        c.kernel = kernels[k];
        autoscaler_digest d;
        autoscaler_digest_init(&d, width);
        EXPECT(autoscaler_extract(&model, &image, &c, scratch, scratch_len, autoscaler_digest_sink, &d),
               AUTOSCALER_STATUS_OK);
        CHECK(d.value == rust_digest);
    }
    autoscaler_digest d;
    autoscaler_digest_init(&d, width);
    EXPECT(autoscaler_extract(&model, &image, &streamed, scratch, streamed_len, autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_OK);
    CHECK(d.value == rust_digest);

    /* RGB565 read in place (a camera's DMA buffer): the digest of its RGB8 expansion
       (NUMERICS.md §1), both byte orders; a stride short of two bytes a pixel is refused. */
    if (info.input_format == AUTOSCALER_PIXEL_RGB8) {
        size_t n = width * height;
        uint8_t *expanded = malloc(3 * n), *le = malloc(2 * n), *be = malloc(2 * n);
        for (size_t i = 0; i < n; i++) {
            const uint8_t *p = pixels + 3 * i;
            unsigned v = ((unsigned)(p[0] >> 3) << 11) | ((unsigned)(p[1] >> 2) << 5) | (p[2] >> 3);
            unsigned r5 = v >> 11, g6 = (v >> 5) & 63, b5 = v & 31;
            expanded[3 * i] = (uint8_t)((r5 << 3) | (r5 >> 2));
            expanded[3 * i + 1] = (uint8_t)((g6 << 2) | (g6 >> 4));
            expanded[3 * i + 2] = (uint8_t)((b5 << 3) | (b5 >> 2));
            le[2 * i] = (uint8_t)(v & 0xff);
            le[2 * i + 1] = (uint8_t)(v >> 8);
            be[2 * i] = (uint8_t)(v >> 8);
            be[2 * i + 1] = (uint8_t)(v & 0xff);
        }
        autoscaler_image rgb = {expanded, 3 * n, width, height, 3 * width, AUTOSCALER_PIXEL_RGB8};
        autoscaler_image views[2] = {{le, 2 * n, width, height, 2 * width, AUTOSCALER_PIXEL_RGB565LE},
                                     {be, 2 * n, width, height, 2 * width, AUTOSCALER_PIXEL_RGB565BE}};
        autoscaler_digest_init(&d, width);
        EXPECT(autoscaler_extract(&model, &rgb, &tiles, scratch, scratch_len, autoscaler_digest_sink, &d),
               AUTOSCALER_STATUS_OK);
        uint64_t expected = d.value;
        for (int v = 0; v < 2; v++) {
            autoscaler_digest_init(&d, width);
            EXPECT(autoscaler_extract(&model, &views[v], &tiles, scratch, scratch_len,
                                      autoscaler_digest_sink, &d),
                   AUTOSCALER_STATUS_OK);
            CHECK(d.value == expected);
            autoscaler_digest_init(&d, width);
            EXPECT(autoscaler_extract(&model, &views[v], &streamed, scratch, streamed_len,
                                      autoscaler_digest_sink, &d),
                   AUTOSCALER_STATUS_OK);
            CHECK(d.value == expected);
            autoscaler_image short_row = views[v];
            short_row.stride_bytes = 2 * width - 1;
            EXPECT(autoscaler_extract(&model, &short_row, &tiles, scratch, scratch_len, never_called,
                                      &calls),
                   AUTOSCALER_STATUS_IMAGE);
        }
        free(expanded);
        free(le);
        free(be);
    }
    /* Two parts of the run, each with its own call, add up to the whole map. */
    autoscaler_digest_init(&d, width);
    for (size_t part = 0; part < 2; part++) {
        autoscaler_config c = tiles;
        c.part_index = part;
        c.part_count = 2;
        EXPECT(autoscaler_extract(&model, &image, &c, scratch, scratch_len, autoscaler_digest_sink, &d),
               AUTOSCALER_STATUS_OK);
    }
    CHECK(d.value == rust_digest && d.pixels == (uint64_t)(width * height));

    /* --- prepared and planned ------------------------------------------------------ */
    EXPECT(autoscaler_extract_prepared(&zeroed_prepared, &image, &tiles, scratch, scratch_len,
                                       autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_extract_prepared(&prepared, &image, &tiles, scratch, pinfo.scratch_len - 1,
                                       autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_BUFFER);
    autoscaler_digest_init(&d, width);
    EXPECT(autoscaler_extract_prepared(&prepared, &image, &tiles, scratch, scratch_len,
                                       autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_OK);
    CHECK(d.value == rust_digest);

    EXPECT(autoscaler_extract_planned(&prepared, &other_plan, &image, scratch, untiled_len,
                                      autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_CONFIG);
    EXPECT(autoscaler_extract_planned(&prepared, &zeroed_plan, &image, scratch, scratch_len,
                                      autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_BAD_HANDLE);
    EXPECT(autoscaler_extract_planned(&prepared, NULL, &image, scratch, scratch_len,
                                      autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract_planned(&prepared, &plan, &image, scratch, pinfo.scratch_len - 1,
                                      autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_extract_planned(&prepared, &plan, &short_stride, scratch, scratch_len,
                                      autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_IMAGE);
    for (int frame = 0; frame < 2; frame++) { /* a plan serves every frame */
        autoscaler_digest_init(&d, width);
        EXPECT(autoscaler_extract_planned(&prepared, &plan, &image, scratch, scratch_len,
                                          autoscaler_digest_sink, &d),
               AUTOSCALER_STATUS_OK);
        CHECK(d.value == rust_digest);
    }

    /* --- into a descriptor buffer -------------------------------------------------- */
    size_t map_len = width * height * info.descriptor_channels;
    int8_t *map = malloc(map_len + 1);
    memset(map, 0x33, map_len + 1);
    EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, map, map_len + 1, NULL, 0),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, map, map_len - 1, NULL, 0),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len - 1, map, map_len, NULL, 0),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, NULL, map_len, NULL, 0),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_extract_into(&model, &short_buffer, &tiles, scratch, scratch_len, map, map_len, NULL, 0),
           AUTOSCALER_STATUS_IMAGE);
    CHECK(all_bytes(map, map_len + 1, 0x33));
    EXPECT(autoscaler_extract_into(&model, &image, &untiled, scratch, untiled_len, map, map_len, NULL, 0),
           AUTOSCALER_STATUS_OK);
    uint64_t map_digest = 0;
    EXPECT(autoscaler_digest_map(map, map_len, width, info.descriptor_channels, &map_digest),
           AUTOSCALER_STATUS_OK);
    CHECK(map_digest == rust_digest);
    CHECK(map[map_len] == 0x33);

    /* --- attention weights into a buffer --------------------------------------------- */
    size_t att_len = width * height * info.scales;
    uint16_t *att = malloc((att_len + 1) * sizeof *att);
    memset(att, 0x77, (att_len + 1) * sizeof *att);
    if (info.variant == AUTOSCALER_VARIANT_ATTENTION) {
        EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, map, map_len, att,
                                       att_len - 1),
               AUTOSCALER_STATUS_BUFFER);
        CHECK(all_bytes(att, (att_len + 1) * sizeof *att, 0x77));
        EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, map, map_len, att,
                                       att_len),
               AUTOSCALER_STATUS_OK);
        long worst = 0;
        for (size_t p = 0; p < width * height; p++) {
            long sum = 0;
            for (size_t k = 0; k < info.scales; k++) sum += att[p * info.scales + k];
            long off = sum > 32768 ? sum - 32768 : 32768 - sum;
            if (off > worst) worst = off;
        }
        CHECK(worst <= (long)info.scales); /* Q15 weights that sum to 1.0, to rounding */
        CHECK(att[att_len] == 0x7777);
        EXPECT(autoscaler_digest_map(map, map_len, width, info.descriptor_channels, &map_digest),
               AUTOSCALER_STATUS_OK);
        CHECK(map_digest == rust_digest);
    } else {
        EXPECT(autoscaler_extract_into(&model, &image, &tiles, scratch, scratch_len, map, map_len, att,
                                       att_len),
               AUTOSCALER_STATUS_CONFIG);
    }

    /* --- two threads, one model and plan, a scratch each ------------------------------ */
    int8_t *scratch2 = malloc(scratch_len);
    job jobs[2] = {{&image, scratch, scratch_len, {0, 0, 0}, AUTOSCALER_STATUS_OK},
                   {&image, scratch2, scratch_len, {0, 0, 0}, AUTOSCALER_STATUS_OK}};
    pthread_t threads[2];
    for (int t = 0; t < 2; t++) CHECK(pthread_create(&threads[t], NULL, run_job, &jobs[t]) == 0);
    for (int t = 0; t < 2; t++) CHECK(pthread_join(threads[t], NULL) == 0);
    for (int t = 0; t < 2; t++) CHECK(jobs[t].status == AUTOSCALER_STATUS_OK && jobs[t].digest.value == rust_digest);
    free(scratch2);

    /* --- resealed corruptions of the header and tables ------------------------------- */
    size_t region = blob_len - 4 < 2048 ? blob_len - 4 : 2048;
    size_t rejected = 0, accepted = 0, extracted = 0;
    int8_t *fuzz_scratch = malloc(1u << 22);
    for (size_t i = 0; i < 300; i++) {
        memcpy(corrupt, blob, blob_len);
        size_t at = (i * 7919u) % region;
        corrupt[at] = (uint8_t)(i % 3 == 0 ? 0xFF : i % 3 == 1 ? 0x00 : corrupt[at] ^ (1u << (i % 8)));
        seal(corrupt, blob_len);
        int32_t st = autoscaler_model_parse(&fuzz_model, corrupt, blob_len);
        if (st != AUTOSCALER_STATUS_OK) {
            CHECK(st == AUTOSCALER_STATUS_MODEL);
            rejected++;
            continue;
        }
        accepted++;
        autoscaler_model_info fi;
        EXPECT(autoscaler_model_get_info(&fuzz_model, &fi), AUTOSCALER_STATUS_OK);
        autoscaler_config small = autoscaler_config_tiles(8, 8);
        size_t need = 0;
        st = autoscaler_scratch_len(&fuzz_model, 16, 12, &small, &need);
        CHECK(engine_status(st));
        if (st != AUTOSCALER_STATUS_OK || need > (1u << 22)) continue;
        st = autoscaler_plan_new(&fuzz_plan, &fuzz_model, 16, 12, &small);
        CHECK(engine_status(st));
        autoscaler_image crop16 = {pixels, pixels_len, 16, 12, width * bpp, fi.input_format};
        autoscaler_digest fd;
        autoscaler_digest_init(&fd, 16);
        st = autoscaler_extract(&fuzz_model, &crop16, &small, fuzz_scratch, need, autoscaler_digest_sink, &fd);
        CHECK(engine_status(st));
        if (st == AUTOSCALER_STATUS_OK) extracted++;
    }
    CHECK(rejected > 0 && rejected + accepted == 300);
    free(fuzz_scratch);
    free(att);

    /* --- digest functions' own errors ---------------------------------------------- */
    uint64_t out = 5;
    EXPECT(autoscaler_digest_map(map, map_len - 1, width, info.descriptor_channels, &out),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_digest_map(map, map_len, 0, info.descriptor_channels, &out),
           AUTOSCALER_STATUS_BUFFER);
    EXPECT(autoscaler_digest_map(NULL, map_len, width, info.descriptor_channels, &out),
           AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_digest_map(map, map_len, width, info.descriptor_channels, NULL),
           AUTOSCALER_STATUS_NULL_POINTER);
    CHECK(out == 5);
    EXPECT(autoscaler_digest_map(map, 0, width, info.descriptor_channels, &out), AUTOSCALER_STATUS_OK);
    CHECK(out == 0);
    EXPECT(autoscaler_digest_init(NULL, width), AUTOSCALER_STATUS_NULL_POINTER);
    autoscaler_tile tile = {0, 0, 2, 1, info.descriptor_channels, map, 2 * info.descriptor_channels};
    EXPECT(autoscaler_digest_sink(NULL, &tile), AUTOSCALER_STATUS_NULL_POINTER);
    EXPECT(autoscaler_digest_sink(&d, NULL), AUTOSCALER_STATUS_NULL_POINTER);
    uint64_t raw_digest[8];
    EXPECT(autoscaler_digest_sink((char *)raw_digest + 1, &tile), AUTOSCALER_STATUS_MISALIGNED);
    autoscaler_digest narrow;
    autoscaler_digest_init(&narrow, 1); /* a 2-wide tile does not fit a 1-wide image */
    EXPECT(autoscaler_digest_sink(&narrow, &tile), AUTOSCALER_STATUS_BUFFER);
    tile.len--; /* a length that is not width × height × channels */
    autoscaler_digest_init(&narrow, width);
    EXPECT(autoscaler_digest_sink(&narrow, &tile), AUTOSCALER_STATUS_BUFFER);
    CHECK(narrow.value == 0 && narrow.pixels == 0);

    /* --- an odd crop: the same view through the stride, every path agreeing -------- */
    size_t cw = width - 27, ch = height - 25;
    autoscaler_image crop = {pixels, pixels_len, cw, ch, width * bpp, info.input_format};
    autoscaler_config odd_tiles = autoscaler_config_tiles(7, 5);
    size_t crop_scratch = 0;
    EXPECT(autoscaler_scratch_len(&model, cw, ch, &odd_tiles, &crop_scratch), AUTOSCALER_STATUS_OK);
    autoscaler_digest_init(&d, cw);
    EXPECT(autoscaler_extract(&model, &crop, &odd_tiles, scratch, crop_scratch, autoscaler_digest_sink, &d),
           AUTOSCALER_STATUS_OK);
    size_t crop_len = cw * ch * info.descriptor_channels;
    EXPECT(autoscaler_extract_into(&model, &crop, &untiled, scratch, untiled_len, map, crop_len, NULL, 0),
           AUTOSCALER_STATUS_OK);
    EXPECT(autoscaler_digest_map(map, crop_len, cw, info.descriptor_channels, &out), AUTOSCALER_STATUS_OK);
    CHECK(d.value == out && d.pixels == (uint64_t)(cw * ch) && out != rust_digest);

    printf("capi_test: model %s (%s, C=%zu, %zu scales, %zu descriptor channels), %zux%zu, "
           "scratch %zu bytes (16x16 tiles), prepared %zu bytes, %llu MACs\n",
           digest_text, info.name, info.channels, info.scales, info.descriptor_channels, width,
           height, scratch_len, prepared_len, (unsigned long long)pinfo.macs);
    printf("capi_test: digest %016llx (Rust API %016llx)\n", (unsigned long long)c_digest,
           (unsigned long long)rust_digest);
    printf("capi_test: 300 resealed corruptions: %zu rejected by the parse, %zu accepted, %zu of those extracted\n",
           rejected, accepted, extracted);
    printf("%d passed, %d failed\n", passed, failed);
    free(blob);
    free(pixels);
    free(corrupt);
    free(odd);
    free(memory);
    free(scratch);
    free(map);
    return failed == 0 ? 0 : 1;
}

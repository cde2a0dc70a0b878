/* The engine from a host C program: parse a model, extract the descriptors of a raw picture
 * into a buffer, print the model's facts, the descriptor digest and the centre pixel's
 * descriptor. Heap buffers here; firmware would use static ones (tests/firmware-c/main.c).
 *
 *   cc -std=c99 -Icapi/include capi/examples/describe.c target/capi-host/capi/libautoscaler_c.a -o describe
 *   ./describe MODEL.asq PIXELS.raw WIDTH HEIGHT
 *
 * PIXELS.raw: packed 8-bit RGB (or gray, for a gray model), row-major; e.g. from
 * `cargo run --release --example digest -- MODEL.asq PICTURE.png --pixels PIXELS.raw`. */
#include <stdio.h>
#include <stdlib.h>

#include "autoscaler.h"

static void *read_all(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    rewind(f);
    void *buf = n > 0 ? malloc((size_t)n) : NULL;
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *len = buf ? (size_t)n : 0;
    return buf;
}

static int fail(const char *what, autoscaler_status status) {
    fprintf(stderr, "describe: %s: %s\n", what, autoscaler_status_name(status));
    return 1;
}

int main(int argc, char **argv) {
    if (argc != 5) {
        fprintf(stderr, "usage: describe MODEL.asq PIXELS.raw WIDTH HEIGHT\n");
        return 2;
    }
    size_t blob_len, pixels_len;
    unsigned char *blob = read_all(argv[1], &blob_len);
    unsigned char *pixels = read_all(argv[2], &pixels_len);
    if (!blob || !pixels) {
        fprintf(stderr, "describe: cannot read %s or %s\n", argv[1], argv[2]);
        return 1;
    }
    size_t width = strtoul(argv[3], NULL, 10), height = strtoul(argv[4], NULL, 10);

    static autoscaler_model model; /* large (AUTOSCALER_MODEL_WORDS words): not on the stack */
    autoscaler_status s = autoscaler_model_parse(&model, blob, blob_len);
    if (s != AUTOSCALER_STATUS_OK) return fail(argv[1], s);
    autoscaler_model_info info;
    autoscaler_model_get_info(&model, &info);
    char identity[AUTOSCALER_MODEL_DIGEST_LEN];
    autoscaler_model_digest(&model, identity, sizeof identity);

    autoscaler_config config = autoscaler_config_tiles(32, 32);
    size_t scratch_len = 0;
    s = autoscaler_scratch_len(&model, width, height, &config, &scratch_len);
    if (s != AUTOSCALER_STATUS_OK) return fail("scratch_len", s);
    size_t map_len = width * height * info.descriptor_channels;
    int8_t *scratch = malloc(scratch_len), *map = malloc(map_len);
    if (!scratch || !map) return 1;

    size_t bpp = info.input_format == AUTOSCALER_PIXEL_RGB8 ? 3 : 1;
    autoscaler_image image = {
        .pixels = pixels, .len = pixels_len, .width = width, .height = height,
        .stride_bytes = width * bpp, .format = info.input_format,
    };
    s = autoscaler_extract_into(&model, &image, &config, scratch, scratch_len, map, map_len, NULL, 0);
    if (s != AUTOSCALER_STATUS_OK) return fail("extract", s);
    uint64_t digest = 0;
    autoscaler_digest_map(map, map_len, width, info.descriptor_channels, &digest);

    printf("model: %s, %s, C=%zu, %zu scales, descriptor scale %g\n", identity, info.name,
           info.channels, info.scales, (double)info.descriptor_scale);
    printf("scratch_bytes: %zu\n", scratch_len);
    printf("digest: %016llx\n", (unsigned long long)digest);
    const int8_t *centre = map + ((height / 2) * width + width / 2) * info.descriptor_channels;
    printf("centre:");
    for (size_t c = 0; c < info.descriptor_channels; c++) printf(" %d", centre[c]);
    printf("\n");
    free(blob);
    free(pixels);
    free(scratch);
    free(map);
    return 0;
}

/* A qemu TCG plugin for tests/firmware/profile.py --plugin: counts how often each translated
 * block executes (an inline add at the block's entry, at nearly the speed of a plain run) and,
 * at exit, writes every instruction address of every translation with its block's count, one
 * "ADDRESS COUNT" line (hex, decimal) each, to the file named by its argument out=FILE.
 * profile.py sums the lines by address: the same per-instruction counts as its qemu block log
 * (`-d in_asm,exec,nochain`), which it parses at about a million instructions a second.
 *
 * Build: cc -O2 -shared -fPIC -o count_plugin.so count_plugin.c (profile.py does it).
 * The declarations below are the few functions of qemu's plugin API (version 1, qemu 7.2's)
 * that it calls; qemu resolves them when it loads the plugin. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

typedef uint64_t qemu_plugin_id_t;
struct qemu_plugin_tb;
struct qemu_plugin_insn;
struct qemu_info_t;
enum qemu_plugin_op { QEMU_PLUGIN_INLINE_ADD_U64 };

void qemu_plugin_register_vcpu_tb_trans_cb(qemu_plugin_id_t id,
                                           void (*cb)(qemu_plugin_id_t, struct qemu_plugin_tb *));
void qemu_plugin_register_vcpu_tb_exec_inline(struct qemu_plugin_tb *tb, enum qemu_plugin_op op,
                                              void *ptr, uint64_t imm);
void qemu_plugin_register_atexit_cb(qemu_plugin_id_t id, void (*cb)(qemu_plugin_id_t, void *),
                                    void *userdata);
size_t qemu_plugin_tb_n_insns(const struct qemu_plugin_tb *tb);
struct qemu_plugin_insn *qemu_plugin_tb_get_insn(const struct qemu_plugin_tb *tb, size_t idx);
uint64_t qemu_plugin_insn_vaddr(const struct qemu_plugin_insn *insn);

__attribute__((visibility("default"))) int qemu_plugin_version = 1;

/* One translation of a block: its execution count and its instructions' addresses. */
struct block {
    uint64_t count;
    struct block *next;
    size_t n;
    uint32_t addr[];
};

static struct block *blocks;
static char out_path[4096];

static void translated(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
    (void)id;
    size_t n = qemu_plugin_tb_n_insns(tb);
    struct block *b = malloc(sizeof *b + n * sizeof b->addr[0]);
    if (!b) {
        abort();
    }
    b->count = 0;
    b->n = n;
    for (size_t i = 0; i < n; i++) {
        b->addr[i] = (uint32_t)qemu_plugin_insn_vaddr(qemu_plugin_tb_get_insn(tb, i));
    }
    b->next = blocks;
    blocks = b;
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &b->count, 1);
}

static void finished(qemu_plugin_id_t id, void *userdata) {
    (void)id;
    (void)userdata;
    FILE *f = fopen(out_path, "w");
    if (!f) {
        perror(out_path);
        return;
    }
    for (struct block *b = blocks; b; b = b->next) {
        if (b->count == 0) {
            continue;
        }
        for (size_t i = 0; i < b->n; i++) {
            fprintf(f, "%x %llu\n", (unsigned)b->addr[i], (unsigned long long)b->count);
        }
    }
    fclose(f);
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id,
                                                               const struct qemu_info_t *info,
                                                               int argc, char **argv) {
    (void)info;
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "out=", 4) == 0 && strlen(argv[i] + 4) < sizeof out_path) {
            strcpy(out_path, argv[i] + 4);
        }
    }
    if (!out_path[0]) {
        fprintf(stderr, "count_plugin: needs out=FILE\n");
        return 1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, translated);
    qemu_plugin_register_atexit_cb(id, finished, NULL);
    return 0;
}

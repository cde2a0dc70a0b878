#!/usr/bin/env bash
# The benchmark table of BENCHMARKS.md in one command:
#
#   tools/bench/run.sh [RUNS]        (default 9 runs per row; prints the Markdown table)
#
# Same pictures (tests/data/images/coffee.png resized to 160×120 and 320×240), same model,
# one thread for every one-thread row:
# - ONNX Runtime f32 and int8 (QDQ) on the PyTorch model exported to ONNX (tools/bench/ort_bench.py,
#   which first checks ORT's output against PyTorch), intra_op_num_threads = 1;
# - the int8 engine (untiled, default 32×32 tiles, and two pictures on two threads) built twice:
#   the default x86-64 target with the portable kernel forced (`--kernel block8`: SSE2,
#   ConvKernel::Block8) and with RUSTFLAGS="-C target-cpu=native" (the kernel the engine detects:
#   ConvKernel::Vnni512 where the CPU has AVX-512 VNNI);
# - the default build as users get it (no RUSTFLAGS, kernel detected at run time), one and two
#   threads, beside the native build;
# - the default build with the AVX2 and the AVX-VNNI kernels forced (`--kernel avx2|avxvnni`,
#   one thread, untiled and tiles), where the CPU has them: what laptops without AVX-512 run;
# - the f32 reference with RAYON_NUM_THREADS=1.
# Model: the shipped model-weights/autoscaler-x4-c32 if its float weights exist, else a
# random-init x4-c32 (tools/train/export.py --random: same architecture, same MACs) converted
# with convert-weights into target/bench/. Before timing, the engine's kernel tests run in the
# native build, so the vectorised path is checked bit-identical to the portable one.
# Needs /root/venv-train (torch) with onnx and onnxruntime (pip install onnx onnxruntime).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
runs="${1:-9}"
py="${PYTHON:-/root/venv-train/bin/python}"
out=target/bench
mkdir -p "$out"
native=(env RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=target/native)

echo "== build (portable and -C target-cpu=native)" >&2
cargo build --release -q -p autoscaler-tools --example bench_table --bin convert-weights
"${native[@]}" cargo build --release -q -p autoscaler-tools --example bench_table
echo "== kernel tests in the native build (vectorised == portable)" >&2
"${native[@]}" cargo test --release -q -p autoscaler --lib --test engine_kernels --test engine_tiling >&2

stem=model-weights/autoscaler-x4-c32
if [ -f "$stem.safetensors" ] && [ -f "$stem.json" ] && [ -f "$stem.asq" ]; then
    weights="$stem.safetensors" config="$stem.json" blob="$stem.asq" model="shipped $stem"
else
    stem="$out/random-x4-c32"
    if [ ! -f "$stem.asq" ]; then
        "$py" tools/train/export.py --random --config tools/train/configs/x4-c32.json --seed 0 \
            --out "$stem" --no-golden >&2
        target/release/convert-weights --weights "$stem.safetensors" --config "$stem.json" \
            --calibration tests/data/calibration --output "$stem.asq.tmp" >/dev/null
        mv "$stem.asq.tmp" "$stem.asq"
    fi
    weights="$stem.safetensors" config="$stem.json" blob="$stem.asq" model="random-init x4-c32 ($stem)"
fi

"$py" - <<'PY'
from PIL import Image
im = Image.open("tests/data/images/coffee.png").convert("RGB")
for w, h in [(160, 120), (320, 240)]:
    im.resize((w, h), Image.BILINEAR).save(f"target/bench/img-{w}x{h}.png")
PY
images=("$out/img-160x120.png" "$out/img-320x240.png")

raw="$out/raw.jsonl"
: > "$raw"
echo "== ONNX Runtime" >&2
"$py" tools/bench/ort_bench.py --weights "$weights" --config "$config" --runs "$runs" \
    --workdir "$out" $(printf -- '--image %s ' "${images[@]}") 2>/dev/null | tee -a "$raw" >&2
echo "== int8 engine (native) and f32 reference" >&2
RAYON_NUM_THREADS=1 target/native/release/examples/bench_table --blob "$blob" \
    --weights "$weights" --config "$config" --runs "$runs" --label "target-cpu=native" \
    "${images[@]}" | tee -a "$raw" >&2
echo "== int8 engine (default build, kernel detected)" >&2
target/release/examples/bench_table --blob "$blob" --runs "$runs" \
    --label "default x86-64 (kernel detected)" "${images[@]}" | tee -a "$raw" >&2
for k in avx2 avx_vnni; do
    if grep -qw "$k" /proc/cpuinfo; then
        name=${k//_/}
        echo "== int8 engine (default build, $name kernel forced)" >&2
        target/release/examples/bench_table --blob "$blob" --runs "$runs" --kernel "$name" \
            --one-thread --label "default x86-64, $name forced" "${images[@]}" | tee -a "$raw" >&2
    fi
done
echo "== int8 engine (portable)" >&2
target/release/examples/bench_table --blob "$blob" --runs "$(( runs < 3 ? runs : 3 ))" --kernel block8 \
    --label "portable x86-64 (block8 forced)" "${images[@]}" | tee -a "$raw" >&2

echo "Model: $model. CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores; load average at the end: $(cut -d' ' -f1-3 /proc/loadavg). $runs runs per row."
"$py" tools/bench/table.py < "$raw"

"""Issue 35 item 5: which int8 rounding of the L2 normalisation (NUMERICS §12) keeps raw int8
inner products closest to cosines. D_q (the fused int8 descriptors before §12) come from the
engine on a shipped blob with the normalise flag cleared (resealed); the rules are applied in
numpy: §12's nearest rounding, the norm correction (with and without letting zeros grow; the
engine's rule keeps zeros), and the cosines of D_q as the ceiling. 48 issue-16 real pairs,
whole-image, raw products (tools/train/README.md, "Descriptors v3: the A/B runs").

    python tools/train/norm_rounding_check.py autoscaler-mcu-c32 [TAG]   # needs target/release/autoscaler
"""
import sys, os, zlib, math, json, time
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
import numpy as np
import matching, wholeval
from engine_eval import engine_describer

name = sys.argv[1] if len(sys.argv) > 1 else "autoscaler-mcu-c32"
blob = bytearray(open(os.path.join(ROOT, "model-weights", f"{name}.asq"), "rb").read())
assert blob[21] & 1
blob[21] &= ~1
blob[-4:] = (zlib.crc32(bytes(blob[:-4])) & 0xFFFFFFFF).to_bytes(4, "little")
import tempfile
path = os.path.join(tempfile.mkdtemp(), f"{name}-nonorm.asq")
open(path, "wb").write(blob)
describe = engine_describer(path, threads=1)

def isqrt_arr(v):
    r = np.floor(np.sqrt(v.astype(np.float64))).astype(np.int64)
    r -= (r * r > v)
    r += ((r + 1) * (r + 1) <= v)
    return r

def rule_a(q):
    """NUMERICS §12 as shipped."""
    q = q.astype(np.int64)
    s = (q * q).sum(-1, keepdims=True)
    r = isqrt_arr(s << 16)
    r = np.maximum(r, 1)
    y = (2 * np.abs(q) * 127 * 256 + r) // (2 * r)
    y = np.minimum(y, 127) * np.sign(q)
    return np.where(s == 0, 0, y)

def correct_norm(y, q, passes, zero_stays=False):
    """Moves single components by one step, each pass the one that brings Σy² closest to 127²."""
    y = y.copy()
    t = 127 * 127
    sgn = np.sign(q)
    for _ in range(passes):
        e = (y * y).sum(-1, keepdims=True) - t          # > 0: too long
        mag = np.abs(y)
        down = np.where(mag >= 1, -2 * mag + 1, 10**9)   # |y|-1
        up = np.where((mag <= 126) & (sgn != 0) & ((mag > 0) | (not zero_stays)), 2 * mag + 1, 10**9)
        delta = np.where(e > 0, down, up)
        new = np.abs(e + delta)
        best = new.argmin(-1)
        bestv = np.take_along_axis(new, best[..., None], -1)
        improve = (bestv < np.abs(e))[..., 0]
        step = np.where(e[..., 0] > 0, -1, 1)
        idx = np.unravel_index(np.arange(best.size), best.shape)
        cur = y[idx + (best.ravel(),)]
        s = np.where(sgn[idx + (best.ravel(),)] != 0, sgn[idx + (best.ravel(),)], 1)
        newmag = np.abs(cur) + step.ravel()
        y[idx + (best.ravel(),)] = np.where(improve.ravel(), s * newmag, cur)
    return y

rules = {
    "A (§12)": rule_a,
    "B2 norm fix 2 passes": lambda q: correct_norm(rule_a(q), q, 2),
    "B2z zeros stay zero": lambda q: correct_norm(rule_a(q), q, 2, zero_stays=True),
}
pairs = wholeval._real_pairs(48, "homography")
res = {k: [] for k in list(rules) + ["cosine of D_q"]}
norms = {k: [] for k in rules}
t0 = time.time()
for i, p in enumerate(pairs):
    q1, q2 = describe(p["image1"]), describe(p["image2"])
    res["cosine of D_q"].append(matching.match_whole_image(q1.astype(np.float32), q2.astype(np.float32), p["h"], step=8, normalize=True))
    for k, f in rules.items():
        y1, y2 = f(q1), f(q2)
        if i < 4:
            n = (y1 * y1).sum(-1)
            norms[k].append(float(np.std(n[n > 0])))
        res[k].append(matching.match_whole_image(y1.astype(np.float32), y2.astype(np.float32), p["h"], step=8, normalize=False))
    if i % 8 == 7:
        print(f"{i+1} pairs, {time.time()-t0:.0f} s", flush=True)
out = {}
for k, rs in res.items():
    pl = matching.pool(rs)
    out[k] = pl
    print(f"{k:24s} MMA@1 {100*pl['mma@1']:.2f} MMA@3 {100*pl['mma@3']:.2f} mutual {100*pl['mutual']:.2f}  norm² std {np.mean(norms.get(k, [float('nan')])):.1f}")
print(json.dumps(out))

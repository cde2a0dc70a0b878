"""Seconds per training iteration of each model on this CPU (issue 16's budget planning).

    nice -n 10 python tools/train/time_iters.py [--configs mcu-c32 mid-c64 ...] [--iters N]

One iteration as train.py runs it: forward of the 2 + 2 images, the loss, backward, Adam step;
batch as in train.py (2 pairs, 192 px crops, 1000 source pixels, 200 window negatives,
``--loss matching`` with its defaults). The batch is rendered once beforehand (train.py renders
in a separate worker process, in parallel). Reports the median wall time and the median CPU
time of this process per iteration: on a shared machine the CPU time is the steadier figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", nargs="+", default=["mcu-c32", "mid-c64", "single-c32", "x2-c32", "x4-c32"])
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--crop", type=int, default=192)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--loss", choices=["paper", "matching"], default="matching")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    import torch

    import losses
    import model as model_lib
    import train

    torch.set_num_threads(args.threads)
    t = time.time()
    _, batch = train.make_batch((0, 0, args.pairs, args.crop, 1000, 200, 32, False, True, "", (), "synthetic"))
    print(f"data: {time.time() - t:.2f} s for one synthetic batch (rendered in train.py's worker)", flush=True)
    i1 = train.to_tensor_u8([b[0] for b in batch])
    i2 = train.to_tensor_u8([b[1] for b in batch])
    x = model_lib.normalize(torch.cat([i1, i2]))
    out = {}
    for name in args.configs:
        path = os.path.join(HERE, "configs", f"{name}.json")
        with open(path) as f:
            cfg = json.load(f)
        torch.manual_seed(0)
        m, _ = train.build_model(cfg)
        m.train()
        loss_fn = losses.MatchingLoss(learn_temperature=True, inputs_normalized=bool(cfg.get("normalize"))) if args.loss == "matching" else None
        params = list(m.parameters()) + ([loss_fn.log_scale] if loss_fn else [])
        opt = torch.optim.Adam(params, lr=1e-3)
        walls, cpus = [], []
        for it in range(args.iters + 1):
            w0, c0 = time.perf_counter(), time.process_time()
            d, _ = m(x)
            d1, d2 = d[: len(batch)], d[len(batch) :]
            if loss_fn is None:
                loss, _ = train.siamese_loss(d1, d2, [b[2] for b in batch], [b[3] for b in batch], "mean")
            else:
                loss, _ = loss_fn(d1, d2, [b[2] for b in batch], [b[3] for b in batch], [b[5] for b in batch])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if it > 0:  # the first iteration warms up allocators and kernels
                walls.append(time.perf_counter() - w0)
                cpus.append(time.process_time() - c0)
        rec = {
            "macs_per_pixel": round(model_lib.macs_per_pixel(cfg)),
            "s_per_iter_wall": round(float(np.median(walls)), 3),
            "s_per_iter_cpu": round(float(np.median(cpus)), 3),
            "load_avg": round(os.getloadavg()[0], 2),
        }
        out[name] = rec
        print(name, json.dumps(rec), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

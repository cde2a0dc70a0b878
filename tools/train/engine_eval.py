"""Int8 descriptors from the Rust engine, for evaluating a quantized blob on the validation pairs.

The images are written as PNG and run through ``autoscaler extract --model BLOB`` (the int8
engine, docs/CLI.md); the ``.npy`` maps it writes are int8 ``[H, W, C]`` whose real value is
``s · q`` with one scale for the whole map (``Model::descriptor_scale``: 1/127 for a normalising
model), so inner products rank candidates exactly as the
real values would (ties included: ties count as wrong, protocol.py).
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from typing import Callable, Dict, List, Optional

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEFAULT_CLI = os.path.join(ROOT, "target", "release", "autoscaler")


def engine_describer(blob: str, cli: str = DEFAULT_CLI, threads: Optional[int] = None) -> Callable[[np.ndarray], np.ndarray]:
    """A function u8 image → int32 ``[H, W, C]`` engine descriptors of ``blob`` (``threads``:
    the engine's ``--threads``, default all cores; the output is the same for any count)."""
    if not os.path.isfile(cli):
        raise FileNotFoundError(f"{cli}: build it with `cargo build --release -p autoscaler-tools`")
    if not os.path.isfile(blob):
        raise FileNotFoundError(blob)
    from skimage.io import imsave

    def describe(image_u8: np.ndarray) -> np.ndarray:
        with tempfile.TemporaryDirectory() as d:
            png, npy = os.path.join(d, "in.png"), os.path.join(d, "out.npy")
            imsave(png, np.ascontiguousarray(image_u8), check_contrast=False)
            cmd = [cli, "extract", "--quiet", "--model", blob, png, "-o", npy]
            if threads:
                cmd += ["--threads", str(threads)]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"autoscaler extract failed ({r.returncode}): {r.stderr.strip()}")
            q = np.load(npy)
        if q.dtype != np.int8 or q.shape[:2] != image_u8.shape[:2]:
            raise RuntimeError(f"unexpected engine output {q.dtype} {q.shape}")
        return q.astype(np.int32)

    return describe

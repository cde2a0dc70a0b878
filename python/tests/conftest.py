"""Shared fixtures: the repository's pictures and models, the `autoscaler` CLI, a PNG writer.

Nothing here writes outside pytest's temporary folders.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import zlib
from pathlib import Path
from typing import List

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
IMAGES = ROOT / "tests" / "data" / "images"
EXAMPLES = ROOT / "examples" / "data"
WEIGHTS = ROOT / "model-weights"
MCU = WEIGHTS / "autoscaler-mcu-c32.asq"
MID = WEIGHTS / "autoscaler-mid-c64.asq"


def cli_path() -> Path:
    """The `autoscaler` binary: $AUTOSCALER_CLI (CI sets it), else the release build."""
    given = os.environ.get("AUTOSCALER_CLI")
    if given:
        path = Path(given)
        if not path.is_file():
            raise FileNotFoundError(f"AUTOSCALER_CLI={given} does not exist")
        return path
    for candidate in (ROOT / "target" / "release" / "autoscaler", shutil.which("autoscaler")):
        if candidate and Path(candidate).is_file():
            return Path(candidate)
    pytest.skip("no autoscaler CLI: build it (cargo build --release) or set AUTOSCALER_CLI")


@pytest.fixture(scope="session")
def cli():
    binary = cli_path()

    def run(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
        result = subprocess.run(
            [str(binary), *map(str, args)], capture_output=True, text=True, timeout=600
        )
        if ok and result.returncode != 0:
            raise AssertionError(
                f"autoscaler {' '.join(map(str, args))} failed ({result.returncode}):\n{result.stderr}"
            )
        return result

    return run


def write_png(path: Path, pixels: np.ndarray) -> None:
    """An 8-bit PNG of `pixels` ((H, W) gray or (H, W, 3) RGB), with zlib only."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim == 2:
        colour, rows = 0, pixels
    else:
        colour, rows = 2, pixels.reshape(pixels.shape[0], -1)
    height, width = pixels.shape[:2]
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + kind
            + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
        )

    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6))
    png += chunk(b"IEND", b"")
    path.write_bytes(png)


def npy_data(path: Path) -> bytes:
    """The data bytes of a format-1.0 .npy (after its header)."""
    raw = path.read_bytes()
    assert raw[:8] == b"\x93NUMPY\x01\x00", raw[:8]
    header_len = struct.unpack("<H", raw[8:10])[0]
    return raw[10 + header_len :]


def read_flo(path: Path) -> np.ndarray:
    """A Middlebury .flo as (H, W, 2) float32 with NaN where invalid (|value| > 1e9)."""
    raw = path.read_bytes()
    assert raw[:4] == b"PIEH"
    width, height = struct.unpack("<ii", raw[4:12])
    data = np.frombuffer(raw[12:], dtype="<f4").reshape(height, width, 2).copy()
    data[np.abs(data) > 1e9] = np.nan
    return data


def cli_matches(path: Path) -> dict:
    return json.loads(path.read_text())


def small_images(folder: Path, count: int, size=(24, 32), seed: int = 0) -> List[Path]:
    """`count` small RGB pictures (smooth gradients plus noise) as PNGs in `folder`."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    paths = []
    for i in range(count):
        base = (xx * (3 + i % 5) + yy * (2 + i % 7) + i) % 256
        noise = rng.integers(0, 40, size=(h, w, 3))
        pixels = (base[..., None] + noise).astype(np.uint8)
        path = folder / f"img{i:04d}.png"
        write_png(path, pixels)
        paths.append(path)
    return paths

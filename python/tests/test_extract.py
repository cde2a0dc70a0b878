"""Model loading, info and extract: byte-identical to `autoscaler extract`, and every error."""

from __future__ import annotations

import hashlib
import json
import threading
import time

import numpy as np
import pytest

import autoscaler
from conftest import EXAMPLES, IMAGES, MCU, MID, WEIGHTS, npy_data, write_png


def sha256(path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def mcu():
    return autoscaler.Model(MCU)


@pytest.fixture(scope="module")
def astronaut():
    return autoscaler.read_image(IMAGES / "astronaut.png")


def test_model_identity_and_info(mcu, cli):
    assert mcu.name == "autoscaler-mcu-c32"
    assert mcu.digest == sha256(MCU)
    assert mcu.identity == autoscaler.ModelIdentity(mcu.name, mcu.digest)
    info = mcu.info()
    expected = json.loads(cli("info", "--json", "--model", MCU).stdout)
    for key, value in expected.items():
        assert info[key] == pytest.approx(value), key
    assert info["channels"] == expected["descriptor_channels"] == 32
    assert info["digest"] == mcu.digest
    assert info["input"] == "rgb"
    assert info["descriptor_scale"] > 0
    assert "autoscaler-mcu-c32" in repr(mcu)


def test_embedded_model_is_the_clis_default(cli, tmp_path):
    model = autoscaler.Model()
    info = model.info()
    expected = json.loads(cli("info", "--json").stdout)
    assert info["name"] == expected["name"]
    assert info["macs_per_pixel"] == pytest.approx(expected["macs_per_pixel"])
    if MID.is_file() and model.name == MID.stem:
        assert model.digest == sha256(MID)
    image = EXAMPLES / "motorcycle-left.png"
    out = tmp_path / "m.npy"
    cli("-q", "extract", image, "-o", out)
    d = model.extract(autoscaler.read_image(image))
    assert d.tobytes() == npy_data(out)
    assert (d.model_name, d.model_digest) == (model.name, model.digest)


def test_from_bytes_is_the_same_model(mcu, astronaut):
    again = autoscaler.Model.from_bytes(MCU.read_bytes(), "autoscaler-mcu-c32")
    assert again.identity == mcu.identity
    assert again.blob == MCU.read_bytes()
    assert np.array_equal(again.extract(astronaut), mcu.extract(astronaut))
    assert autoscaler.Model.from_bytes(MCU.read_bytes()).name == "<bytes>"


@pytest.mark.parametrize("picture", ["astronaut.png", "chelsea.png"])
def test_descriptors_byte_identical_to_the_cli(mcu, cli, tmp_path, picture):
    out = tmp_path / "cli.npy"
    cli("-q", "extract", IMAGES / picture, "-o", out, "--model", MCU)
    d = mcu.extract(autoscaler.read_image(IMAGES / picture))
    assert d.dtype == np.int8 and d.ndim == 3 and d.shape[2] == 32
    assert d.flags.c_contiguous
    assert d.tobytes() == npy_data(out)


def test_threads_tiles_bgr_gray_and_float32(mcu, astronaut, cli, tmp_path):
    base = mcu.extract(astronaut)
    assert np.array_equal(mcu.extract(astronaut, threads=1), base)
    assert np.array_equal(mcu.extract(astronaut, threads=2, tile=16), base)
    assert np.array_equal(mcu.extract(astronaut, tile=7), base)
    bgr = np.ascontiguousarray(astronaut[..., ::-1])
    assert np.array_equal(mcu.extract(bgr, bgr=True), base)
    f = mcu.extract(astronaut, dtype="float32")
    assert f.dtype == np.float32 and f.descriptor_scale == base.descriptor_scale
    assert np.array_equal(f, base.astype(np.float32) * np.float32(base.descriptor_scale))
    assert f.identity == base.identity
    # A gray picture: the CLI reads it as R = G = B; an (H, W) or (H, W, 1) array is the same.
    gray = astronaut[..., 1].copy()
    png = tmp_path / "gray.png"
    write_png(png, gray)
    out = tmp_path / "gray.npy"
    cli("-q", "extract", png, "-o", out, "--model", MCU)
    assert mcu.extract(gray).tobytes() == npy_data(out)
    assert mcu.extract(gray[..., None]).tobytes() == npy_data(out)


def test_reference_matches_the_clis_float(cli, tmp_path, astronaut):
    model = autoscaler.Model(MCU)
    out = tmp_path / "f.npy"
    cli(
        "-q", "extract", IMAGES / "astronaut.png", "-o", out, "--float",
        "--weights", WEIGHTS / "autoscaler-mcu-c32.safetensors",
    )
    d = model.extract(astronaut, reference=True)
    assert d.dtype == np.float32
    assert d.tobytes() == npy_data(out)
    sidecar = json.loads((tmp_path / "f.npy.json").read_text())
    assert d.model_digest == sidecar["model"]["digest"] != model.digest
    assert d.descriptor_scale is None


def test_descriptors_subclass_keeps_identity(mcu, astronaut):
    d = mcu.extract(astronaut)
    assert isinstance(d, autoscaler.Descriptors) and isinstance(d, np.ndarray)
    crop = d[4:20, 8:40]
    assert crop.identity == mcu.identity
    import pickle

    back = pickle.loads(pickle.dumps(d))
    assert back.identity == mcu.identity and np.array_equal(back, d)
    plain = np.asarray(d)
    assert type(plain) is np.ndarray


def test_gil_is_released_while_the_engine_runs():
    model = autoscaler.Model(MID)
    image = np.ascontiguousarray(np.tile(autoscaler.read_image(EXAMPLES / "motorcycle-left.png"), (2, 2, 1)))
    ticks = 0
    done = threading.Event()

    def work():
        model.extract(image, threads=1)
        done.set()

    worker = threading.Thread(target=work)
    started = time.perf_counter()
    worker.start()
    while not done.is_set():
        ticks += 1
        time.sleep(0)
    worker.join()
    elapsed = time.perf_counter() - started
    # With the GIL held for the whole call, this loop could not run meanwhile (a tick or two
    # before and after); released, it spins thousands of times.
    assert ticks > 200, (elapsed, ticks)


# --- errors ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "image, message",
    [
        ([[1, 2, 3]], "must be a numpy array, got list"),
        (np.zeros((8, 8, 3), dtype=np.float64), "must be uint8"),
        (np.zeros((8, 8, 3), dtype=np.int8), "must be uint8"),
        (np.zeros((8, 8, 4), dtype=np.uint8), "drop the alpha channel"),
        (np.zeros((8, 8, 2), dtype=np.uint8), "3 channels (RGB) or 1 (gray)"),
        (np.zeros((2, 8, 8, 3), dtype=np.uint8), "shape (H, W, 3) or (H, W)"),
        (np.zeros((8,), dtype=np.uint8), "shape (H, W, 3) or (H, W)"),
        (np.zeros((0, 8, 3), dtype=np.uint8), "empty"),
        (np.zeros((8, 0), dtype=np.uint8), "empty"),
        (np.zeros((8, 16, 3), dtype=np.uint8)[:, ::2], "C-contiguous"),
        (np.zeros((8, 8, 3), dtype=np.uint8)[..., ::-1], "C-contiguous"),
        (np.zeros((8, 8, 3), dtype=np.uint8).transpose(1, 0, 2)[:, :4], "C-contiguous"),
    ],
)
def test_bad_images_raise_image_error(mcu, image, message):
    with pytest.raises(autoscaler.ImageError) as error:
        mcu.extract(image)
    assert message in str(error.value)
    assert isinstance(error.value, ValueError)
    assert isinstance(error.value, autoscaler.AutoscalerError)


def test_too_large_image_is_refused_before_any_work(mcu):
    side = autoscaler._native.MAX_DIMENSION + 1
    wide = np.lib.stride_tricks.as_strided(np.zeros(3, np.uint8), (1, side, 3), (0, 0, 1))
    with pytest.raises(autoscaler.ImageError, match="at most"):
        mcu.extract(wide)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"dtype": "int16"}, "dtype must be 'int8' or 'float32'"),
        ({"threads": 0}, "threads must be at least 1"),
        ({"tile": 0}, "tile must be at least 1"),
        ({"reference": True, "dtype": "int8"}, "float32"),
        ({"reference": True, "tile": 16}, "tile"),
    ],
)
def test_bad_arguments_raise_value_error(mcu, astronaut, kwargs, message):
    with pytest.raises(ValueError, match=message):
        mcu.extract(astronaut, **kwargs)


def test_model_errors(tmp_path, astronaut):
    with pytest.raises(autoscaler.ModelError, match="missing.asq"):
        autoscaler.Model(tmp_path / "missing.asq")
    with pytest.raises(autoscaler.ModelError, match=r"model <bytes>: .*"):
        autoscaler.Model.from_bytes(b"not a model")
    truncated = MCU.read_bytes()[:1000]
    with pytest.raises(autoscaler.ModelError, match="model cut"):
        autoscaler.Model.from_bytes(truncated, "cut")
    with pytest.raises(autoscaler.ModelError, match="astronaut"):
        autoscaler.Model(IMAGES / "astronaut.png")
    with pytest.raises(autoscaler.ModelError, match="float weights"):
        autoscaler.Model.from_bytes(MCU.read_bytes()).extract(astronaut, reference=True)
    lonely = tmp_path / "lonely.asq"
    lonely.write_bytes(MCU.read_bytes())
    with pytest.raises(autoscaler.ModelError, match="no float weights beside"):
        autoscaler.Model(lonely).extract(astronaut, reference=True)


def test_read_image_errors(tmp_path):
    with pytest.raises(autoscaler.ImageError, match="missing.png"):
        autoscaler.read_image(tmp_path / "missing.png")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG but not really")
    with pytest.raises(autoscaler.ImageError, match="junk.png"):
        autoscaler.read_image(junk)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(autoscaler.ImageError, match="not a picture"):
        autoscaler.read_image(text)

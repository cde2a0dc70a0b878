"""Model identity with descriptors: save/load and the sidecar, the CLI on saved files, and
`match` refusing two different models (in Python and in the CLI)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

import autoscaler
from conftest import IMAGES, MCU, MID, cli_matches
from test_match import LEFT, RIGHT, assert_same_as_cli


@pytest.fixture(scope="module")
def mcu():
    return autoscaler.Model(MCU)


@pytest.fixture(scope="module")
def pair(mcu):
    a, b = autoscaler.read_image(LEFT), autoscaler.read_image(RIGHT)
    return a, b, mcu.extract(a), mcu.extract(b)


@pytest.mark.parametrize("picture", ["astronaut.png", "chelsea.png"])
def test_save_writes_the_bytes_the_cli_writes(mcu, cli, tmp_path, picture):
    out = tmp_path / "cli.npy"
    cli("-q", "extract", IMAGES / picture, "-o", out, "--model", MCU)
    d = mcu.extract(autoscaler.read_image(IMAGES / picture))
    mine = tmp_path / "py.npy"
    autoscaler.save(mine, d)
    assert mine.read_bytes() == out.read_bytes()
    assert (tmp_path / "py.npy.json").read_text() == (tmp_path / "cli.npy.json").read_text()
    sidecar = json.loads((tmp_path / "cli.npy.json").read_text())
    assert sidecar["model"] == {"name": mcu.name, "digest": mcu.digest}
    assert sidecar["shape"] == list(d.shape)
    assert sidecar["descriptor_scale"] == pytest.approx(d.descriptor_scale)
    assert autoscaler.load(out).identity == mcu.identity


def test_the_cli_matches_files_saved_from_python_alike(pair, cli, tmp_path):
    _, _, da, db = pair
    autoscaler.save(tmp_path / "a.npy", da)
    autoscaler.save(tmp_path / "b.npy", db)
    out = tmp_path / "m.json"
    cli("-q", "match", tmp_path / "a.npy", tmp_path / "b.npy", "-o", out)
    assert_same_as_cli(autoscaler.match(da, db), cli_matches(out))


def test_match_refuses_descriptors_of_different_models(pair, tmp_path, cli):
    a, b, da, _ = pair
    mid = autoscaler.Model(MID)
    db_mid = mid.extract(b)
    # Same channel count needed to get as far as a model check in the engine: compare digests
    # first, whatever the channels.
    with pytest.raises(autoscaler.MatchError, match="different models") as error:
        autoscaler.match(da, db_mid)
    assert "autoscaler-mcu-c32 (sha256:" in str(error.value)
    assert "autoscaler-mid-c64 (sha256:" in str(error.value)
    # The same blob under another name is the same model.
    renamed = autoscaler.Model.from_bytes(MCU.read_bytes(), "renamed")
    autoscaler.match(da, renamed.extract(b))
    # The CLI refuses the same two files.
    autoscaler.save(tmp_path / "a.npy", da)
    autoscaler.save(tmp_path / "b.npy", db_mid)
    result = cli("match", tmp_path / "a.npy", tmp_path / "b.npy", ok=False)
    assert result.returncode == 1
    assert "different models" in result.stderr and "autoscaler-mid-c64" in result.stderr


def test_same_channels_different_models_are_refused(pair):
    _, b, da, _ = pair
    x4 = autoscaler.Model(MCU.parent / "autoscaler-x4-c32.asq")
    db = x4.extract(b)
    assert db.shape[2] == da.shape[2] == 32
    with pytest.raises(autoscaler.MatchError, match="different models"):
        autoscaler.match(da, db)


def test_unknown_identity_warns_once_side(pair, tmp_path, cli):
    _, _, da, db = pair
    with pytest.warns(autoscaler.ModelIdentityWarning, match="B carries no model identity"):
        autoscaler.match(da, np.asarray(db))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        autoscaler.match(np.asarray(da), np.asarray(db))  # two plain arrays: no check, no warning
    # The CLI: a .npy without sidecar beside one with gets a warning, not an error.
    autoscaler.save(tmp_path / "a.npy", da)
    np.save(tmp_path / "b.npy", np.asarray(db))
    result = cli("match", tmp_path / "a.npy", tmp_path / "b.npy", "-o", tmp_path / "m.csv")
    assert "carries no model identity" in result.stderr and "no sidecar" in result.stderr


def test_save_load_and_stale_sidecars(pair, tmp_path):
    _, _, da, _ = pair
    path = tmp_path / "d.npy"
    autoscaler.save(path, da)
    back = autoscaler.load(path)
    assert back.identity == da.identity and np.array_equal(back, da)
    assert back.descriptor_scale == da.descriptor_scale
    assert np.array_equal(np.load(path), da)  # a plain .npy for numpy
    np.save(path, np.asarray(da)[:10])  # rewritten by another tool: the sidecar is stale
    with pytest.warns(autoscaler.ModelIdentityWarning, match="another version"):
        stale = autoscaler.load(path)
    assert stale.identity is None
    (tmp_path / "d.npy.json").unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert autoscaler.load(path).identity is None
    with pytest.raises(FileNotFoundError):
        autoscaler.load(tmp_path / "missing.npy")
    (tmp_path / "junk.npy").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a .npy"):
        autoscaler.load(tmp_path / "junk.npy")
    with pytest.raises(ValueError, match=".npy"):
        autoscaler.save(tmp_path / "d.txt", da)

"""autoscaler.batch on a local Dask cluster of two worker processes: many small images, every
output present and correct, a rerun after an interrupted run computes only the missing ones,
and a worker killed mid-way does not lose images."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import autoscaler
from conftest import MCU, small_images

distributed = pytest.importorskip("distributed")

COUNT = int(os.environ.get("AUTOSCALER_BATCH_COUNT", "1000"))


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    client = distributed.Client(cluster)
    yield client
    client.close()
    cluster.close()


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("images")
    small_images(folder / "a", COUNT // 2)
    small_images(folder / "b" / "c", COUNT - COUNT // 2, seed=1)
    return folder


@pytest.fixture(scope="module")
def mcu():
    return autoscaler.Model(MCU)


def check_outputs(mcu, report, sample=None):
    assert len(report.outputs) == report.total
    items = sorted(report.outputs.items())
    if sample is not None:
        items = items[:: max(1, len(items) // sample)]
    for image, out in items:
        d = autoscaler.load(out)
        assert d.identity == mcu.identity, out
        expected = mcu.extract(autoscaler.read_image(image), threads=1)
        assert np.array_equal(d, expected), out


def test_many_small_images_on_two_workers(client, images, mcu, tmp_path):
    seen = []
    report = autoscaler.batch(
        images, tmp_path / "out", model=mcu, client=client,
        progress=lambda done, total: seen.append((done, total)),
    )
    assert report.total == COUNT
    assert report.computed == COUNT and report.skipped == 0 and not report.failed
    # One .npy per picture, mirrored folders, a sidecar each, no temporary file left.
    outs = sorted((tmp_path / "out").rglob("*.npy"))
    assert len(outs) == COUNT
    assert (tmp_path / "out" / "b" / "c" / "img0000.npy").is_file()
    assert all(Path(str(p) + ".json").is_file() for p in outs)
    assert not list((tmp_path / "out").rglob("*.tmp"))
    assert seen[-1] == (COUNT, COUNT) and len(seen) == COUNT + 1
    check_outputs(mcu, report, sample=50)
    print(f"\nbatch of {COUNT} {32}x{24} images on 2 workers: {report.seconds:.1f} s")
    # Rerun: nothing to do.
    again = autoscaler.batch(images, tmp_path / "out", model=mcu, client=client, progress=False)
    assert again.computed == 0 and again.skipped == COUNT


def test_rerun_after_an_interrupted_run_computes_only_the_missing(images, mcu, tmp_path, client):
    out = tmp_path / "out"
    script = textwrap.dedent(
        f"""
        import autoscaler, distributed
        if __name__ == "__main__":
            cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1,
                                               processes=True, dashboard_address=":0")
            client = distributed.Client(cluster)
            autoscaler.batch({str(images)!r}, {str(out)!r}, model={str(MCU)!r},
                             client=client, progress=False)
        """
    )
    # Its own session, so the whole run (client, scheduler, nannies, workers) is killed at once.
    run = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline:
            finished = len(list(out.rglob("*.npy.json"))) if out.exists() else 0
            if finished >= COUNT // 5 or run.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
        run.wait()
    complete = sum(
        autoscaler._native.is_complete(str(p), mcu.digest) for p in out.rglob("*.npy")
    )
    assert 0 < complete < COUNT, f"the run was not interrupted mid-way ({complete} done)"
    # Leave a half-written output behind too: a .npy without its sidecar.
    victim = next(p for p in sorted(out.rglob("*.npy")))
    Path(str(victim) + ".json").unlink()
    complete -= 1

    report = autoscaler.batch(images, out, model=mcu, client=client, progress=False)
    assert report.skipped == complete
    assert report.computed == COUNT - complete
    assert not report.failed
    check_outputs(mcu, report, sample=50)
    assert autoscaler.load(victim).identity == mcu.identity


def test_a_worker_killed_mid_way_loses_nothing(images, mcu, tmp_path):
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    )
    client = distributed.Client(cluster)
    killed = []

    def kill_one(done, total):
        if not killed and done >= total // 4:
            victim = sorted(client.scheduler_info()["workers"])[0]
            pid = client.run(os.getpid, workers=[victim])[victim]
            killed.append(pid)
            # The worker process dies at once, mid-task, as on a crashed machine (the nanny
            # starts another; the scheduler gives its tasks to the other worker).
            os.kill(pid, signal.SIGKILL)

    try:
        report = autoscaler.batch(
            images, tmp_path / "out", model=mcu, client=client, progress=kill_one
        )
    finally:
        client.close()
        cluster.close()
    assert killed
    assert report.computed == COUNT and not report.failed
    check_outputs(mcu, report, sample=50)


def test_bad_pictures_are_reported_and_the_rest_described(mcu, tmp_path, client):
    paths = small_images(tmp_path / "in", 6)
    (tmp_path / "in" / "broken.png").write_bytes(b"\x89PNG broken")
    report = autoscaler.batch(tmp_path / "in", tmp_path / "out", model=mcu, client=client, progress=False)
    assert report.total == 7 and report.computed == 6
    assert [Path(p).name for p, _ in report.failed] == ["broken.png"]
    assert "broken.png" in report.failed[0][1]
    assert len(list((tmp_path / "out").glob("*.npy"))) == 6
    # Another model: every output is recomputed, not skipped.
    other = autoscaler.Model(MCU.parent / "autoscaler-x4-c32.asq")
    again = autoscaler.batch(paths, tmp_path / "out", model=other, client=client, progress=False)
    assert again.computed == 6 and again.skipped == 0
    assert autoscaler.load(tmp_path / "out" / "img0000.npy").identity == other.identity


def test_batch_argument_errors(tmp_path, mcu):
    with pytest.raises(ValueError, match="not a folder"):
        autoscaler.batch(tmp_path / "missing", tmp_path / "out", model=mcu)
    a, b = tmp_path / "x" / "p.png", tmp_path / "x" / "p.jpg"
    a.parent.mkdir()
    a.write_bytes(b"")
    b.write_bytes(b"")
    with pytest.raises(ValueError, match="would both be written"):
        autoscaler.batch([a, b], tmp_path / "out", model=mcu)
    with pytest.raises(ValueError, match="dtype"):
        autoscaler.batch([a], tmp_path / "out", model=mcu, dtype="int4")
    with pytest.raises(autoscaler.ModelError):
        autoscaler.batch([a], tmp_path / "out", model=tmp_path / "missing.asq")

"""``autoscaler.batch``: describe many images on a Dask cluster, one ``.npy`` per image.

Dask (``dask.distributed``) schedules; this module only maps :meth:`autoscaler.Model.extract`
over the images and makes the outputs safe to resume:

- each image's descriptors go to their own ``.npy`` (and its identity sidecar), written by
  one task only, atomically (a temporary file in the output folder, then a rename): no shared
  store with concurrent writers, and a killed worker or client leaves either the complete
  output or none;
- an output is complete when its ``.npy`` parses and its sidecar describes that very file and
  names this model's digest (``autoscaler._native.is_complete``); a rerun skips complete
  outputs and computes the others (missing, half-written, stale, or another model's);
- the model's bytes are sent to each worker once (``Client.scatter``) and loaded once per
  worker process, so workers on other machines need no model file, only this package.

The output folder must be visible to every worker (a shared file system) when the cluster
spans machines.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Tuple, Union

from . import _native

__all__ = ["BatchReport", "batch", "IMAGE_SUFFIXES"]

#: Picture suffixes a folder is searched for (the CLI reads PNG and JPEG).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class BatchReport:
    """What :func:`batch` did."""

    total: int = 0
    """Images given."""
    computed: int = 0
    """Images described in this run (whose output was missing or incomplete at its start)."""
    skipped: int = 0
    """Images whose output was already complete (not recomputed)."""
    failed: List[Tuple[str, str]] = field(default_factory=list)
    """``(image, message)`` of each image that could not be described (e.g. not a picture)."""
    outputs: Dict[str, str] = field(default_factory=dict)
    """Image path → output ``.npy`` path, for every image given."""
    seconds: float = 0.0
    """Wall time of the run."""


def _images_and_outputs(
    images: Union[PathLike, Iterable[PathLike]], out_dir: Path, root: Optional[PathLike]
) -> List[Tuple[str, str]]:
    if isinstance(images, (str, os.PathLike)) and Path(images).is_dir():
        base = Path(images)
        paths = sorted(
            p
            for p in base.rglob("*")
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
        )
        if root is None:
            root = base
    elif isinstance(images, (str, os.PathLike)):
        raise ValueError(f"{os.fspath(images)}: not a folder (give a folder or a list of images)")
    else:
        paths = [Path(p) for p in images]
    if not paths:
        return []
    absolute = [p.resolve() for p in paths]
    if root is None:
        root_path = Path(os.path.commonpath([str(p.parent) for p in absolute]))
    else:
        root_path = Path(root).resolve()
    pairs = []
    seen: Dict[str, str] = {}
    for given, path in zip(paths, absolute):
        try:
            relative = path.relative_to(root_path)
        except ValueError:
            raise ValueError(f"{given}: not under the root folder {root_path}") from None
        out = str(out_dir / relative.with_suffix(".npy"))
        if out in seen:
            raise ValueError(
                f"{seen[out]} and {given} would both be written to {out}; rename one of them"
            )
        seen[out] = str(given)
        pairs.append((str(given), out))
    return pairs


# One model per worker process, by digest: loaded from the scattered bytes on first use.
_MODELS: Dict[str, Any] = {}


def _describe(
    image: str,
    out: str,
    blob: bytes,
    name: str,
    digest: str,
    dtype: str,
    threads: int,
    tile: Optional[int],
) -> Tuple[str, str, str]:
    """The task: ``(image, "done" | "failed", message)``. Idempotent: an output that is
    already complete is not recomputed (Dask runs a task again when the worker holding its
    result dies). Never raises for a bad picture (that is a result); raises for a model whose
    bytes do not match its digest."""
    from . import Model, read_image, save
    from ._errors import AutoscalerError

    if _native.is_complete(out, digest):
        return (image, "done", "")
    model = _MODELS.get(digest)
    if model is None:
        model = Model.from_bytes(blob, name)
        if model.digest != digest:
            raise RuntimeError(f"model bytes for {name} do not match digest {digest}")
        _MODELS[digest] = model
    try:
        pixels = read_image(image)
        descriptors = model.extract(pixels, threads=threads, tile=tile, dtype=dtype)
    except AutoscalerError as e:
        return (image, "failed", str(e))
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    save(out, descriptors)
    return (image, "done", "")


def _stderr_progress() -> Callable[[int, int], None]:
    last = [0.0]

    def show(done: int, total: int) -> None:
        now = time.monotonic()
        if done == total or now - last[0] >= 1.0:
            last[0] = now
            print(f"autoscaler.batch: {done}/{total}", file=sys.stderr, flush=True)

    return show


def batch(
    images: Union[PathLike, Iterable[PathLike]],
    out_dir: PathLike,
    *,
    model: Any = None,
    client: Any = None,
    root: Optional[PathLike] = None,
    dtype: str = "int8",
    threads: int = 1,
    tile: Optional[int] = None,
    progress: Union[bool, Callable[[int, int], None]] = True,
    n_workers: Optional[int] = None,
) -> BatchReport:
    """Describes every image into ``out_dir``, one ``.npy`` (+ identity sidecar) per image,
    on a Dask cluster; resumable.

    ``images``: a folder (every ``.png``/``.jpg``/``.jpeg`` under it, recursively) or a list
    of picture paths. The output of ``root/sub/x.png`` is ``out_dir/sub/x.npy``; ``root`` is
    the folder, or for a list the deepest folder holding them all (or ``root=``).

    ``model``: an :class:`autoscaler.Model`, a blob path, blob bytes, or ``None`` (the
    embedded model). ``client``: a ``distributed.Client`` (e.g. connected to a real cluster
    with ``Client("tcp://scheduler:8786")``); without one, the current client if any, else a
    ``LocalCluster`` of ``n_workers`` processes (default: one per core) for this call.
    ``dtype``, ``threads`` (engine threads per task, default 1: the cluster parallelises over
    images), ``tile``: as for :meth:`autoscaler.Model.extract`.

    ``progress``: ``True`` prints ``done/total`` to stderr about once a second; a callable
    gets ``(done, total)`` after every finished image; ``False`` is silent.

    Outputs that are already complete for this model are skipped (counted in
    :attr:`BatchReport.skipped`); pictures that cannot be read are reported in
    :attr:`BatchReport.failed`, the others still described.
    """
    from distributed import as_completed, get_client

    from . import Model

    started = time.monotonic()
    if dtype not in ("int8", "float32"):
        raise ValueError(f"dtype must be 'int8' or 'float32', got {dtype!r}")
    if threads < 1:
        raise ValueError("threads must be at least 1")
    if tile is not None and tile < 1:
        raise ValueError("tile must be at least 1")
    if model is None:
        model = Model()
    elif isinstance(model, (bytes, bytearray, memoryview)):
        model = Model.from_bytes(bytes(model))
    elif not isinstance(model, Model):
        model = Model(model)
    out_path = Path(out_dir)
    out_path.mkdir(parents=True, exist_ok=True)
    pairs = _images_and_outputs(images, out_path, root)
    report = BatchReport(total=len(pairs), outputs=dict(pairs))
    todo = [(image, out) for image, out in pairs if not _native.is_complete(out, model.digest)]
    report.skipped = len(pairs) - len(todo)
    show: Optional[Callable[[int, int], None]]
    if progress is True:
        show = _stderr_progress()
    elif callable(progress):
        show = progress
    else:
        show = None
    if show is not None:
        show(report.skipped, report.total)
    if not todo:
        report.seconds = time.monotonic() - started
        return report

    owned = []
    if client is None:
        try:
            client = get_client()
        except ValueError:
            from distributed import Client, LocalCluster

            cluster = LocalCluster(
                n_workers=n_workers or os.cpu_count() or 1,
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
            )
            client = Client(cluster)
            owned = [client, cluster]
    try:
        blob = client.scatter(model.blob, broadcast=True, hash=False)
        futures = client.map(
            _describe,
            [image for image, _ in todo],
            [out for _, out in todo],
            blob=blob,
            name=model.name,
            digest=model.digest,
            dtype=dtype,
            threads=threads,
            tile=tile,
            pure=False,
        )
        done = report.skipped
        for future in as_completed(futures):
            image, status, message = future.result()
            if status == "done":
                report.computed += 1
            else:
                report.failed.append((image, message))
            done += 1
            if show is not None:
                show(done, report.total)
    finally:
        for resource in owned:
            resource.close()
    report.seconds = time.monotonic() - started
    return report

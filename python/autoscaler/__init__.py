"""AutoScaler dense descriptors from Python.

The int8 engine of the ``autoscaler`` Rust project (the same code, the same bytes as the
``autoscaler`` command line) on numpy arrays::

    import autoscaler
    model = autoscaler.Model()                      # the embedded default model
    d = model.extract(image)                        # (H, W, 3) uint8 -> (H, W, C) int8

Every descriptor array carries the identity of the model that computed it
(:class:`Descriptors`: ``model_name``, ``model_digest``).
"""

from __future__ import annotations

import os
from typing import Any, Dict, NamedTuple, Optional, Union

import numpy as np

from . import _native
from ._errors import (
    AutoscalerError,
    ImageError,
    MatchError,
    ModelError,
    ModelIdentityWarning,
)

__all__ = [
    "AutoscalerError",
    "Descriptors",
    "ImageError",
    "MatchError",
    "Model",
    "ModelError",
    "ModelIdentity",
    "ModelIdentityWarning",
    "read_image",
]

__version__: str = _native.__version__

PathLike = Union[str, "os.PathLike[str]"]


class ModelIdentity(NamedTuple):
    """Which model computed a descriptor map."""

    name: str
    """File stem of the model (or the embedded model's name); informative only."""
    digest: str
    """``sha256:`` and the hex SHA-256 of the model file: equal digests, same model."""


class Descriptors(np.ndarray):
    """An ``(H, W, C)`` descriptor map: a numpy array that knows its model.

    A subclass of :class:`numpy.ndarray`, so every numpy (and torch, via ``torch.from_numpy``)
    function takes it as it is, without a copy. Three attributes say where it came from:

    ``model_name``, ``model_digest``
        the model's name and the SHA-256 of its blob (``None`` when unknown);
    ``descriptor_scale``
        the real value of one int8 step (``None`` for the f32 reference's descriptors).

    Views and slices keep the attributes (a crop is still that model's descriptors); so does
    arithmetic. ``np.asarray(d)`` is the plain array when you mean to drop them.
    """

    model_name: Optional[str]
    model_digest: Optional[str]
    descriptor_scale: Optional[float]

    def __new__(
        cls,
        array: Any,
        model_name: Optional[str] = None,
        model_digest: Optional[str] = None,
        descriptor_scale: Optional[float] = None,
    ) -> "Descriptors":
        obj = np.asarray(array).view(cls)
        obj.model_name = model_name
        obj.model_digest = model_digest
        obj.descriptor_scale = descriptor_scale
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.model_name = getattr(obj, "model_name", None)
        self.model_digest = getattr(obj, "model_digest", None)
        self.descriptor_scale = getattr(obj, "descriptor_scale", None)

    def __reduce__(self) -> Any:
        # Pickle (and so Dask, multiprocessing) keeps the identity.
        constructor, args, state = super().__reduce__()  # type: ignore[misc]
        identity = (self.model_name, self.model_digest, self.descriptor_scale)
        return constructor, args, (state, identity)

    def __setstate__(self, state: Any) -> None:
        array_state, identity = state
        super().__setstate__(array_state)  # type: ignore[misc]
        self.model_name, self.model_digest, self.descriptor_scale = identity

    @property
    def identity(self) -> Optional[ModelIdentity]:
        """The :class:`ModelIdentity`, or ``None`` when unknown."""
        if self.model_name is None or self.model_digest is None:
            return None
        return ModelIdentity(self.model_name, self.model_digest)


class Model:
    """A quantized AutoScaler model (``.asq`` blob) run by the int8 engine.

    ``Model()`` is the model embedded in this build (the one ``autoscaler extract`` uses
    without ``--model``); ``Model(path)`` loads a blob; :meth:`from_bytes` takes one in memory.
    The blob is validated (magic, version, CRC, offsets) on load: an invalid one raises
    :class:`ModelError` with the engine's message.

    A model may be used from several Python threads at once: :meth:`extract` releases the GIL
    while the engine runs.
    """

    __slots__ = ("_native",)

    def __init__(self, path: Optional[PathLike] = None) -> None:
        self._native = _native.Model(None if path is None else os.fspath(path))

    @classmethod
    def from_bytes(cls, blob: bytes, name: str = "<bytes>") -> "Model":
        """A model from the bytes of a blob; ``name`` labels its descriptors."""
        model = cls.__new__(cls)
        model._native = _native.Model.from_bytes(bytes(blob), name)
        return model

    @property
    def name(self) -> str:
        """The model's name: the file stem, or the embedded model's name."""
        return self._native.name

    @property
    def digest(self) -> str:
        """``sha256:`` and the hex SHA-256 of the blob."""
        return self._native.digest

    @property
    def blob(self) -> bytes:
        """The blob's bytes (a copy): ``Model.from_bytes(m.blob, m.name)`` is the same model."""
        return self._native.blob

    @property
    def identity(self) -> ModelIdentity:
        """Name and digest, as every descriptor array of this model carries them."""
        return ModelIdentity(self._native.name, self._native.digest)

    def info(self) -> Dict[str, Any]:
        """The model's figures, as ``autoscaler info --json`` prints them, and more.

        Keys: ``name``, ``digest``, ``channels`` (descriptor channels), ``macs_per_pixel``
        (untiled, at ``info_size`` = 320×240), ``scratch_16`` / ``scratch_32`` (scratch bytes
        with 16×16 / 32×32 tiles at that size), ``recompute_16`` / ``recompute_32`` (their MACs
        relative to an untiled run), ``descriptor_scale``, ``normalized``, ``input``
        (``"rgb"`` or ``"gray"``), ``variant``, ``scales``, ``ops``, ``layers``, ``params``,
        ``flash_bytes``, ``format_version``, ``untrained``.
        """
        return self._native.info()

    def extract(
        self,
        image: np.ndarray,
        *,
        threads: Optional[int] = None,
        tile: Optional[int] = None,
        dtype: Optional[str] = None,
        bgr: bool = False,
        reference: bool = False,
    ) -> Descriptors:
        """Dense descriptors of one image.

        ``image``: ``(H, W, 3)`` ``uint8`` RGB (``bgr=True`` for OpenCV's channel order), or
        ``(H, W)`` / ``(H, W, 1)`` gray (replicated to R = G = B for an RGB model, exactly as
        the CLI reads a gray PNG), C-contiguous. Anything else raises :class:`ImageError`.

        Returns an ``(H, W, C)`` :class:`Descriptors`: ``int8`` (the default; the real value is
        ``descriptor_scale · q``) or, with ``dtype="float32"``, those values times the model's
        descriptor scale. ``reference=True`` runs the f32 reference instead (float32), where
        the float weights are at hand: the embedded model's, or the ``.safetensors`` and
        ``.json`` beside the blob; its descriptors carry the float weights' identity.

        ``threads`` (default: all cores) splits the tile rows between threads; ``tile`` (pixels)
        sets the engine's tile edge (default: a full-width band per thread). Neither changes a
        byte of the output. The conv kernel is chosen at run time as in the CLI
        (``AUTOSCALER_KERNEL`` forces one). The GIL is released while the engine runs.
        """
        array, name, digest, scale = self._native.extract(
            image, threads=threads, tile=tile, dtype=dtype, bgr=bgr, reference=reference
        )
        out = array.view(Descriptors)
        out.model_name = name
        out.model_digest = digest
        out.descriptor_scale = scale
        return out

    def __repr__(self) -> str:
        return repr(self._native)


def read_image(path: PathLike) -> np.ndarray:
    """A picture file (8-bit gray or colour PNG / JPEG) as ``(H, W, 3)`` uint8 RGB, decoded
    exactly as the CLI decodes it (gray pictures give R = G = B). Raises :class:`ImageError`."""
    return _native.read_image(os.fspath(path))

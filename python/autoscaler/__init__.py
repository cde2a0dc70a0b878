"""AutoScaler dense descriptors from Python.

The int8 engine of the ``autoscaler`` Rust project (the same code, the same bytes as the
``autoscaler`` command line) on numpy arrays::

    import autoscaler
    model = autoscaler.Model()                      # the embedded default model
    d = model.extract(image)                        # (H, W, 3) uint8 -> (H, W, C) int8
    m = autoscaler.match(d, model.extract(image2))  # sparse matches, as `autoscaler match`

Every descriptor array carries the identity of the model that computed it
(:class:`Descriptors`: ``model_name``, ``model_digest``), :func:`save` writes it beside the
``.npy`` as the CLI does, and :func:`match` refuses descriptors of two different models.
:func:`batch` describes many images (a folder, a list) on a Dask cluster.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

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
    "BatchReport",
    "Descriptors",
    "Geometry",
    "ImageError",
    "MatchError",
    "Matches",
    "Model",
    "ModelError",
    "ModelIdentity",
    "ModelIdentityWarning",
    "batch",
    "evaluate",
    "flow",
    "load",
    "match",
    "read_image",
    "save",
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
        reduced: Any = super().__reduce__()
        constructor, args, state = reduced[:3]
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


def _identity_of(x: Any) -> Optional[Tuple[str, str]]:
    name = getattr(x, "model_name", None)
    digest = getattr(x, "model_digest", None)
    if isinstance(name, str) and isinstance(digest, str):
        return (name, digest)
    return None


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
        relative to an untiled run), ``descriptor_scale``, ``normalized``, ``norm_rounding``
        (``"nearest"`` or ``"norm-exact"``, NUMERICS.md §12), ``input_norm`` (``"none"`` or
        ``"image"``, §13), ``input`` (``"rgb"`` or ``"gray"``), ``variant``, ``scales``, ``ops``, ``layers``, ``params``,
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


@dataclass(frozen=True)
class Geometry:
    """The robust geometric model a match was verified with (``geometry=``)."""

    kind: str
    """``"homography"`` or ``"fundamental"``."""
    matrix: np.ndarray
    """``(3, 3)`` float64, mapping pixels of A to B (homography) or ``x_B^T F x_A = 0``."""
    inliers: int
    """Matches kept as its inliers (all of :attr:`Matches.a`)."""
    threshold: float
    """The inlier threshold in pixels."""


@dataclass(frozen=True)
class Matches:
    """Sparse correspondences from image A to image B, as ``autoscaler match`` finds them.

    Match ``i`` takes pixel ``a[i]`` of A (``x, y``) to ``b[i]`` of B (sub-pixel unless
    ``subpixel=False``) with inner product ``scores[i]``.
    """

    a: np.ndarray
    """``(N, 2)`` float32 source pixels ``(x, y)`` in A."""
    b: np.ndarray
    """``(N, 2)`` float32 target positions ``(x2, y2)`` in B."""
    scores: np.ndarray
    """``(N,)`` float64 inner products at the integer matches (raw i32 units for int8)."""
    stages: List[Tuple[str, int]] = field(default_factory=list)
    """Matches left after each stage of the pipeline, first the source points."""
    geometry: Optional[Geometry] = None
    """The fitted model with ``geometry=``, else ``None``."""
    size: Tuple[int, int] = (0, 0)
    """``(width, height)`` of A."""

    def __len__(self) -> int:
        return int(self.a.shape[0])

    @property
    def flow(self) -> np.ndarray:
        """``(N, 2)`` displacements ``b − a``."""
        return self.b - self.a


def match(
    a: np.ndarray,
    b: np.ndarray,
    *,
    points: Optional[Union[np.ndarray, Sequence[Tuple[int, int]]]] = None,
    step: int = 8,
    whole_image: bool = False,
    search: Optional[str] = None,
    threads: Optional[int] = None,
    similarity: Optional[str] = None,
    radius: Optional[int] = None,
    radius_y: Optional[int] = None,
    fb_threshold: Optional[float] = None,
    no_fb: bool = False,
    mutual: bool = False,
    min_score: Optional[float] = None,
    ratio: Optional[float] = None,
    subpixel: bool = True,
    support: Optional[int] = None,
    support_radius: Optional[int] = None,
    support_tolerance: Optional[float] = None,
    geometry: Optional[str] = None,
    inlier_threshold: Optional[float] = None,
    seed: Optional[int] = None,
) -> Matches:
    """Sparse matches from descriptor map ``a`` to ``b``: ``autoscaler match``'s pipeline
    and options (docs/CLI.md), one keyword per flag.

    ``a``, ``b``: ``(H, W, C)`` int8 or float32 arrays of equal ``C`` and dtype (any sizes,
    any strides). When both are :class:`Descriptors` of different models (different
    digests) this raises :class:`MatchError`; when only one carries an identity it warns
    (:class:`ModelIdentityWarning`).

    Source points: a grid centred in A (``step``, default 8) or ``points`` (``(N, 2)``
    integer ``x, y``). Search: a window of ``radius`` (default 32; ``radius_y`` vertically, 0
    for a rectified pair) or ``whole_image=True`` (mutual nearest neighbours over all of B,
    cosine; ``threads``; ``search``: ``"coarse-to-fine"``, the default, linear in the pixels,
    or ``"exhaustive"``, every pixel for every point, quadratic). ``similarity``: ``"cosine"`` or ``"dot"`` (default: cosine for
    whole-image, dot otherwise). Filters in order: ``min_score``, ``ratio``, forward-backward
    ``fb_threshold`` (default 3 px; ``no_fb=True`` skips it), ``mutual``; then sub-pixel
    refinement (``subpixel``), neighbour ``support`` (``support_radius``,
    ``support_tolerance``) and ``geometry`` (``"homography"`` or ``"fundamental"``, LO-RANSAC
    with ``inlier_threshold`` px and ``seed``). Options that the CLI refuses together raise
    :class:`ValueError`.

    Returns :class:`Matches` (possibly empty: where the CLI reports that no match survived,
    this returns zero matches).
    """
    warning = _native.check_models(_identity_of(a), _identity_of(b), "A", "B")
    if warning is not None:
        warnings.warn(
            warning.removeprefix("warning: "),
            ModelIdentityWarning,
            stacklevel=2,
        )
    point_array = None
    if points is not None:
        try:
            point_array = np.ascontiguousarray(points, dtype=np.int64)
        except (TypeError, ValueError) as e:
            raise MatchError(f"points must be (N, 2) integers: {e}") from None
        if point_array.ndim != 2 or point_array.shape[1] != 2:
            raise MatchError(f"points must have shape (N, 2), got shape {point_array.shape}")
        if point_array.shape[0] == 0:
            raise MatchError("no source points to match")
    result = _native.match_maps(
        a,
        b,
        points=point_array,
        step=step,
        whole_image=whole_image,
        search=search,
        threads=threads,
        similarity=similarity,
        radius=radius,
        radius_y=radius_y,
        fb_threshold=fb_threshold,
        no_fb=no_fb,
        mutual=mutual,
        min_score=min_score,
        ratio=ratio,
        subpixel=subpixel,
        support=support,
        support_radius=support_radius,
        support_tolerance=support_tolerance,
        geometry=geometry,
        inlier_threshold=inlier_threshold,
        seed=seed,
    )
    g = result["geometry"]
    return Matches(
        a=result["a"],
        b=result["b"],
        scores=result["scores"],
        stages=[(str(s), int(n)) for s, n in result["stages"]],
        geometry=None if g is None else Geometry(g["kind"], g["matrix"], g["inliers"], g["threshold"]),
        size=tuple(result["size"]),  # type: ignore[arg-type]
    )


def _match_arrays(matches: Any) -> Tuple[np.ndarray, np.ndarray]:
    if isinstance(matches, Matches):
        sources, targets = matches.a, matches.b
    else:
        try:
            sources, targets = matches
        except (TypeError, ValueError):
            raise MatchError(
                "matches must be autoscaler.Matches or a pair (sources, targets) of (N, 2) arrays"
            ) from None
    sources = np.ascontiguousarray(sources, dtype=np.float32)
    targets = np.ascontiguousarray(targets, dtype=np.float32)
    if sources.ndim != 2 or targets.ndim != 2:
        raise MatchError(
            f"matches need (N, 2) source and target points, got shapes {sources.shape} and {targets.shape}"
        )
    return sources, targets


def flow(
    image_a: np.ndarray,
    matches: Union[Matches, Tuple[np.ndarray, np.ndarray]],
    *,
    interpolation: str = "affine",
    neighbours: Optional[int] = None,
    tau: Optional[float] = None,
    edge_weight: Optional[float] = None,
    ridge: Optional[float] = None,
    edge_sigma: Optional[float] = None,
    outlier_threshold: Optional[float] = None,
    no_outlier_filter: bool = False,
    bgr: bool = False,
    return_report: bool = False,
) -> Any:
    """Dense flow of image A from its matches, as ``autoscaler flow``: the matches
    interpolated along A's edges (EpicFlow-style).

    ``image_a``: A as for :meth:`Model.extract` (its edges steer the interpolation).
    ``matches``: :class:`Matches` from :func:`match`, or ``(sources, targets)`` ``(N, 2)``
    arrays. ``interpolation``: ``"affine"`` (default), ``"nw"`` or ``"nearest"``; the other
    keywords are the CLI's flags (``--neighbours``, ``--tau``, ``--edge-weight``, ``--ridge``,
    ``--edge-sigma``, ``--outlier-threshold``, ``--no-outlier-filter``) with its defaults.

    Returns the ``(H, W, 2)`` float32 flow ``(u, v)`` (pixel ``(x, y)`` of A goes to
    ``(x + u, y + v)`` in B; NaN where there is none), and with ``return_report=True`` also
    the counts (``seeds``, ``outliers``, ``affine_cells``, ``mean_cells``).
    """
    sources, targets = _match_arrays(matches)
    field_, report = _native.flow(
        image_a,
        sources,
        targets,
        interpolation=interpolation,
        neighbours=neighbours,
        tau=tau,
        edge_weight=edge_weight,
        ridge=ridge,
        edge_sigma=edge_sigma,
        outlier_threshold=outlier_threshold,
        no_outlier_filter=no_outlier_filter,
        bgr=bgr,
    )
    return (field_, report) if return_report else field_


def evaluate(
    prediction: Union[Matches, np.ndarray],
    *,
    gt: Optional[Union[PathLike, np.ndarray]] = None,
    homography: Optional[np.ndarray] = None,
    disp_scale: Optional[float] = None,
) -> Dict[str, Any]:
    """Scores matches or a flow against ground truth: ``autoscaler eval --json``.

    ``prediction``: :class:`Matches`, or an ``(H, W, 2)`` flow (NaN where none).
    ``gt``: a ground-truth file (``.flo``, KITTI ``.png``, ``.pfm`` flow or disparity, gray
    ``.png`` disparity with ``disp_scale``) or an array: an ``(H, W, 2)`` flow or an
    ``(H, W)`` disparity (NaN / inf where unknown). ``homography``: instead of ``gt``, the
    ``3×3`` homography from A to B (matches only; reports MMA@1/2/3/5 and, with a fitted
    homography, the corner error).

    Returns the CLI's report as a dict.
    """
    if isinstance(gt, (str, os.PathLike)):
        gt = os.fspath(gt)
    if isinstance(prediction, Matches):
        fitted = None
        if prediction.geometry is not None and prediction.geometry.kind == "homography":
            fitted = np.ascontiguousarray(prediction.geometry.matrix, dtype=np.float64)
        text = _native.evaluate_matches(
            np.ascontiguousarray(prediction.a, dtype=np.float32),
            np.ascontiguousarray(prediction.b, dtype=np.float32),
            [float(s) for s in prediction.scores],
            list(prediction.stages),
            gt=gt,
            homography=None
            if homography is None
            else np.ascontiguousarray(homography, dtype=np.float64),
            disp_scale=disp_scale,
            fitted=fitted,
            size=prediction.size if prediction.size[0] > 0 else None,
        )
    else:
        if homography is not None:
            raise ValueError("homography scores matches (autoscaler.Matches), not a flow")
        if gt is None:
            raise ValueError("give gt: a ground-truth file, flow or disparity")
        text = _native.evaluate_flow(prediction, gt, disp_scale)
    return json.loads(text)


def read_image(path: PathLike) -> np.ndarray:
    """A picture file (8-bit gray or colour PNG / JPEG) as ``(H, W, 3)`` uint8 RGB, decoded
    exactly as the CLI decodes it (gray pictures give R = G = B). Raises :class:`ImageError`."""
    return _native.read_image(os.fspath(path))


def save(path: PathLike, descriptors: np.ndarray) -> None:
    """Writes descriptors as ``.npy`` (NumPy format 1.0, the bytes ``autoscaler extract``
    writes) and, for :class:`Descriptors` with an identity, the sidecar ``path + ".json"``
    that :func:`load` and ``autoscaler match`` check. Each file is written atomically
    (temporary file, then rename), the ``.npy`` first."""
    identity = _identity_of(descriptors)
    scale = getattr(descriptors, "descriptor_scale", None)
    _native.save(
        os.fspath(path),
        np.asarray(descriptors),
        None if identity is None else identity[0],
        None if identity is None else identity[1],
        scale,
    )


def load(path: PathLike) -> Descriptors:
    """Reads a descriptor ``.npy`` (from :func:`save` or ``autoscaler extract``) with its model
    identity from the sidecar. Without a sidecar the identity is ``None``; a sidecar that
    describes another version of the file is ignored with a :class:`ModelIdentityWarning`."""
    array, identity, reason = _native.load(os.fspath(path))
    if identity is None:
        if reason is not None and not reason.startswith("no sidecar"):
            warnings.warn(reason, ModelIdentityWarning, stacklevel=2)
        return Descriptors(array)
    name, digest, scale = identity
    return Descriptors(array, name, digest, scale)


from ._batch import BatchReport, batch  # noqa: E402  (it uses Model and save)

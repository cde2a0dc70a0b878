"""The exceptions and warnings of :mod:`autoscaler` (raised by the native module too)."""

from __future__ import annotations

__all__ = [
    "AutoscalerError",
    "ModelError",
    "ImageError",
    "MatchError",
    "ModelIdentityWarning",
]


class AutoscalerError(Exception):
    """Base class of every error :mod:`autoscaler` raises on purpose."""


class ModelError(AutoscalerError):
    """A model file or blob that cannot be used (unreadable, invalid, no float weights for
    ``reference=True``); the message is the engine's."""


class ImageError(AutoscalerError, ValueError):
    """An image the engine cannot take: not a numpy array, not ``uint8``, not ``(H, W, 3)`` or
    ``(H, W)``, empty, not C-contiguous, too large, or a picture file that cannot be decoded."""


class MatchError(AutoscalerError, ValueError):
    """Descriptor maps (or matches) that cannot be matched, interpolated or evaluated: different
    models, dtypes or channel counts, wrong shapes, points outside A, or a failure of the
    pipeline itself (e.g. no geometric model could be fitted)."""


class ModelIdentityWarning(UserWarning):
    """One of two matched descriptor maps carries no model identity, so the check that both
    come from the same model could not be made."""

"""Type stubs of ``autoscaler._native``, the Rust extension under the ``autoscaler`` package.

Use the package's own names (``autoscaler.Model``, ``autoscaler.match``, ...): these are the
private building blocks they call.
"""

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import numpy.typing as npt

MAX_DIMENSION: int
__version__: str

class Model:
    def __init__(self, path: Optional[str] = None) -> None: ...
    @staticmethod
    def from_bytes(blob: bytes, name: str = "<bytes>") -> "Model": ...
    @property
    def name(self) -> str: ...
    @property
    def digest(self) -> str: ...
    @property
    def blob(self) -> bytes: ...
    @property
    def untrained(self) -> bool: ...
    def info(self) -> Dict[str, Any]: ...
    def extract(
        self,
        image: npt.NDArray[np.uint8],
        *,
        threads: Optional[int] = None,
        tile: Optional[int] = None,
        dtype: Optional[str] = None,
        bgr: bool = False,
        reference: bool = False,
    ) -> Tuple[np.ndarray, str, str, Optional[float]]: ...

def embedded_model_name() -> Optional[str]: ...
def read_image(path: str) -> npt.NDArray[np.uint8]: ...
def save(
    path: str,
    descriptors: np.ndarray,
    name: Optional[str] = None,
    digest: Optional[str] = None,
    descriptor_scale: Optional[float] = None,
) -> None: ...
def load(
    path: str,
) -> Tuple[np.ndarray, Optional[Tuple[str, str, Optional[float]]], Optional[str]]: ...
def is_complete(path: str, digest: str) -> bool: ...
def check_models(
    a: Optional[Tuple[str, str]],
    b: Optional[Tuple[str, str]],
    label_a: str = "A",
    label_b: str = "B",
) -> Optional[str]: ...
def match_maps(
    a: np.ndarray,
    b: np.ndarray,
    *,
    points: Optional[npt.NDArray[np.int64]] = None,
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
) -> Dict[str, Any]: ...
def flow(
    image: npt.NDArray[np.uint8],
    sources: npt.NDArray[np.float32],
    targets: npt.NDArray[np.float32],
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
) -> Tuple[npt.NDArray[np.float32], Dict[str, int]]: ...
def evaluate_flow(predicted: np.ndarray, gt: Any, disp_scale: Optional[float] = None) -> str: ...
def evaluate_matches(
    sources: npt.NDArray[np.float32],
    targets: npt.NDArray[np.float32],
    scores: Sequence[float],
    stages: List[Tuple[str, int]],
    *,
    gt: Any = None,
    homography: Optional[npt.NDArray[np.float64]] = None,
    disp_scale: Optional[float] = None,
    fitted: Optional[npt.NDArray[np.float64]] = None,
    size: Optional[Tuple[int, int]] = None,
) -> str: ...
class _RustApi:
    """The engine's Rust API prepared once on one image (bench/overhead.py)."""

    def __init__(self, model: Model, image: npt.NDArray[np.uint8]) -> None: ...
    def run(self) -> int: ...

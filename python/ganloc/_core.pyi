"""Type stubs for ganloc's Rust extension. The documented API is in :mod:`ganloc`."""

from typing import Literal, Optional

import numpy as np
import numpy.typing as npt

__version__: str

class GanlocValueError(ValueError): ...
class ShapeError(GanlocValueError): ...
class ParameterError(GanlocValueError): ...
class NonFiniteError(GanlocValueError): ...

def default_threads() -> int: ...

# --- ssim (rust/src/ssim.rs) ---
def score_matrix(
    q: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    db: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    *,
    window: Literal["gaussian", "uniform"] = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
    out: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
) -> Optional[npt.NDArray[np.float32]]: ...
def ssim(
    a: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    b: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    *,
    window: Literal["gaussian", "uniform"] = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
) -> float: ...
def simd_kernel() -> str: ...

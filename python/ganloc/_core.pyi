"""Type stubs for ganloc's Rust extension. The documented API is in :mod:`ganloc`."""

from typing import Literal, Optional, final

import numpy as np
import numpy.typing as npt

__version__: str
__all__ = [
    "Curve", "FlowMatch", "GanlocValueError", "GroundTruth", "NonFiniteError", "ParameterError",
    "RowScan", "SeqSearch", "SeqStep", "ShapeError", "SsimOptions", "__version__",
    "default_threads", "enhance_contrast_inplace", "flow_match", "pr_binary_curve", "pr_counts",
    "pr_matches_curve", "pr_multi_curve", "pr_scan_rows", "prepare_database", "sad_matrix",
    "score_matrix", "score_prepared", "seqslam_search", "seqslam_search_last",
    "seqslam_velocities", "simd_kernel", "ssim",
]

class GanlocValueError(ValueError): ...
class ShapeError(GanlocValueError): ...
class ParameterError(GanlocValueError): ...
class NonFiniteError(GanlocValueError): ...

def default_threads() -> int: ...

# --- ssim (rust/src/ssim.rs) ---
@final
class SsimOptions:
    """The SSIM options of ``score_matrix`` and ``ssim``, converted once."""
    def __new__(
        cls,
        *,
        window: Literal["gaussian", "uniform"] = "gaussian",
        win_size: Optional[int] = None,
        sigma: float = 1.5,
        data_range: float = 1.0,
        normalize: bool = True,
        k1: float = 0.01,
        k2: float = 0.03,
    ) -> SsimOptions: ...

def score_matrix(
    q: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    db: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    options: SsimOptions,
    *,
    out: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
) -> Optional[npt.NDArray[np.float32]]: ...
def ssim(
    a: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    b: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    options: SsimOptions,
) -> float: ...
def prepare_database(
    db: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    options: SsimOptions,
    *,
    out: Optional[npt.NDArray[np.uint32]] = None,
    threads: Optional[int] = None,
) -> Optional[npt.NDArray[np.uint32]]: ...
def score_prepared(
    q: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    db: npt.NDArray[np.uint32],
    options: SsimOptions,
    *,
    rows: Optional[npt.NDArray[np.int64]] = None,
    out: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
) -> Optional[npt.NDArray[np.float32]]: ...
def simd_kernel() -> str: ...

# --- pr (rust/src/pr.rs) --- public API: ganloc.evaluation.metrics
_I64 = npt.NDArray[np.int64]
_F64 = npt.NDArray[np.float64]

@final
class GroundTruth:
    """Hard and soft ground truth as CSR patterns (checked where they are used)."""
    def __new__(
        cls,
        n_queries: int,
        n_db: int,
        hard_indptr: _I64,
        hard_indices: _I64,
        soft_indptr: _I64,
        soft_indices: _I64,
    ) -> GroundTruth: ...

@final
class Curve:
    """A precision-recall curve in scikit-learn's layout (``tp``/``fp`` empty when not stored)."""
    @property
    def precision(self) -> _F64: ...
    @property
    def recall(self) -> _F64: ...
    @property
    def thresholds(self) -> _F64: ...
    @property
    def tp(self) -> _I64: ...
    @property
    def fp(self) -> _I64: ...
    @property
    def n_relevant(self) -> int: ...
    @property
    def fp_tail(self) -> _I64: ...
    @property
    def max_recall_gap(self) -> Optional[float]: ...
    @property
    def outcome(self) -> Optional[npt.NDArray[np.int8]]: ...

@final
class RowScan:
    """Best match, its score and the rank of the best hard match per query row."""
    @property
    def best_index(self) -> _I64: ...
    @property
    def best_score(self) -> _F64: ...
    @property
    def rank(self) -> _I64: ...

def pr_scan_rows(
    scores: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    gt: Optional[GroundTruth] = None,
    *,
    higher_is_better: bool = True,
    threads: Optional[int] = None,
) -> RowScan: ...
def pr_matches_curve(
    best_index: npt.NDArray[np.int64] | npt.NDArray[np.uint64],
    confidence: npt.NDArray[np.float64],
    gt: GroundTruth,
    *,
    higher_is_better: bool = True,
    protocol: Literal["single", "vprbench"] = "single",
) -> Curve: ...
def pr_multi_curve(
    scores: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    gt: GroundTruth,
    *,
    higher_is_better: bool = True,
    binned: Optional[int] = None,
    threads: Optional[int] = None,
) -> Curve: ...
def pr_binary_curve(
    scores: npt.NDArray[np.float32] | npt.NDArray[np.float64],
    labels: npt.NDArray[np.bool_],
    *,
    higher_is_better: bool = True,
    binned: Optional[int] = None,
    threads: Optional[int] = None,
) -> Curve: ...
def pr_counts(
    precision: npt.NDArray[np.float64],
    recall: npt.NDArray[np.float64],
    n_thresholds: int,
    n_relevant: int,
    fp_tail: npt.NDArray[np.int64],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]: ...

# --- seqslam (rust/src/seqslam.rs, rust/src/flow.rs) ---
def sad_matrix(
    q: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    db: npt.NDArray[np.uint8] | npt.NDArray[np.float32],
    *,
    threads: Optional[int] = None,
) -> npt.NDArray[np.float32]: ...
def enhance_contrast_inplace(
    diff: npt.NDArray[np.float32], r: int, *, threads: Optional[int] = None
) -> None: ...
def seqslam_velocities(
    ds: int, vmin: float, vmax: float, v_step: Optional[float] = None
) -> list[float]: ...
@final
class SeqSearch:
    """What the trajectory search found per query."""
    @property
    def best_index(self) -> _I64: ...
    @property
    def best_start(self) -> _I64: ...
    @property
    def best_velocity(self) -> _I64: ...
    @property
    def best_score(self) -> npt.NDArray[np.float32]: ...
    @property
    def ratio(self) -> npt.NDArray[np.float32]: ...
    @property
    def valid(self) -> npt.NDArray[np.bool_]: ...
    @property
    def length(self) -> npt.NDArray[np.uint32]: ...

@final
class FlowMatch:
    """The min-cost-flow association."""
    @property
    def index(self) -> _I64: ...
    @property
    def matched(self) -> npt.NDArray[np.bool_]: ...
    @property
    def node_cost(self) -> _F64: ...
    @property
    def total_cost(self) -> float: ...

def seqslam_search(
    dd: npt.NDArray[np.float32],
    *,
    ds: int,
    velocities: list[float],
    window: str = "centred",
    r_window: int = 10,
    border: str = "truncate",
    scores: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
) -> SeqSearch: ...
@final
class SeqStep:
    """What the one-frame causal search found for the newest query frame."""
    @property
    def best_index(self) -> int: ...
    @property
    def best_start(self) -> int: ...
    @property
    def best_velocity(self) -> int: ...
    @property
    def best_score(self) -> float: ...
    @property
    def ratio(self) -> float: ...
    @property
    def valid(self) -> bool: ...
    @property
    def length(self) -> int: ...
    @property
    def scores(self) -> Optional[npt.NDArray[np.float32]]: ...

def seqslam_search_last(
    window: npt.NDArray[np.float32],
    *,
    ds: int,
    velocities: list[float],
    r_window: int = 10,
    return_scores: bool = False,
    threads: Optional[int] = None,
) -> SeqStep: ...
def flow_match(
    cost: npt.NDArray[np.float32], *, fan_out: int, hidden_cost: float
) -> FlowMatch: ...

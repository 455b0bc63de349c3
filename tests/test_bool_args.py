"""Boolean options are bools, not truthy values (issue 26.9): ``higher_is_better="no"`` used to
mean True. Every metric entry point refuses a non-bool with a TypeError naming it."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import pytest
from ganloc.evaluation import metrics as M
from ganloc.exceptions import check_bool

S = np.array([[0.9, 0.1], [0.2, 0.8], [0.7, 0.6]])
GT = M.gt_from_tolerance(3, 2, 0)
BEST = np.array([0, 1, 0])
CONF = np.array([0.9, 0.8, 0.7])

CALLS: dict[str, Callable[[Any], Any]] = {
    "best_matches": lambda h: M.best_matches(S, higher_is_better=h),
    "pr_curve single": lambda h: M.pr_curve(S, GT, higher_is_better=h),
    "pr_curve multi": lambda h: M.pr_curve(S, GT, protocol="multi", higher_is_better=h),
    "pr_from_matches": lambda h: M.pr_from_matches(BEST, CONF, GT, higher_is_better=h),
    "binary_pr_curve": lambda h: M.binary_pr_curve(np.array([True, False, True]),
                                                   np.array([0.3, 0.2, 0.9]),
                                                   higher_is_better=h),
    "evaluate": lambda h: M.evaluate(S, GT, higher_is_better=h, ks=(1,)),
    "evaluate_matches": lambda h: M.evaluate_matches(BEST, CONF, GT, higher_is_better=h),
    "recall_at_k": lambda h: M.recall_at_k(S, GT, (1,), higher_is_better=h),
}


@pytest.mark.parametrize("name", sorted(CALLS))
@pytest.mark.parametrize("value", ["no", "False", "", 0, 1, None, [False]])
def test_higher_is_better_must_be_a_bool(name: str, value: Any) -> None:
    with pytest.raises(TypeError, match=r"^higher_is_better: expected a bool"):
        CALLS[name](value)


@pytest.mark.parametrize("name", sorted(CALLS))
def test_numpy_bools_are_bools(name: str) -> None:
    def key(r: Any) -> Any:
        return repr(r) if not hasattr(r, "to_dict") else r.to_dict()

    assert key(CALLS[name](np.bool_(False))) == key(CALLS[name](False))


def test_check_bool() -> None:
    assert check_bool(True, "x") is True and check_bool(np.bool_(False), "x") is False
    with pytest.raises(TypeError, match=r"^flag: expected a bool \(True or False\), got str 'no'"):
        check_bool("no", "flag")

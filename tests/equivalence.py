"""The step-for-step comparison of a batched env with single envs, shared by the equivalence tests."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np


def step_alongside(
    venv: Any,
    singles: list[Any],
    actions: Iterable[np.ndarray],
    check: Callable[[int, dict, dict], None] | None = None,
) -> dict[str, int]:
    """Step ``venv`` and its single envs with the same actions (N, 1); a single env is reset where the batched one
    autoresets (next step). Asserts equal observations, rewards and flags and calls ``check(i, vinfo, info)``
    on every sub-env's step. Returns how many episodes terminated and were truncated."""
    done = np.zeros(len(singles), bool)
    counts = {"terminated": 0, "truncated": 0}
    for act in actions:
        vo, vr, vterm, vtrunc, vinfo = venv.step(act)
        for i, env in enumerate(singles):
            if done[i]:  # NEXT_STEP autoreset: this step resets the sub-env
                o, info = env.reset()
                r, term, trunc = 0.0, False, False
            else:
                o, r, term, trunc, info = env.step(act[i])
            np.testing.assert_array_equal(vo[i], o)
            assert vr[i] == r and vterm[i] == term and vtrunc[i] == trunc
            if check is not None:
                check(i, vinfo, info)
            done[i] = term or trunc
            counts["terminated"] += bool(term)
            counts["truncated"] += bool(trunc)
    return counts

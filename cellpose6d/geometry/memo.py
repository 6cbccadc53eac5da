"""Per-call memo (this thread): within :func:`call_memo` (one ``Pipeline.run``) a pure
function of the call's arrays is computed once for every stage that asks, e.g. an instance's
back-projected points (refiners, FPFH), their voxel subsample (every refinement of the
instance's hypotheses) and a mesh's depth at a pose (verification and the collision scene). Dropped when the block exits, so nothing outlives the call.

Keys name their input arrays by identity; the memo keeps those arrays alive (an id is not
reused while it is held). The stages do not write into their inputs or into memoised
results (which stay writeable: Open3D takes only writeable buffers). Outside a
``call_memo`` block every call computes afresh.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator

_LOCAL = threading.local()  # .memo: this thread's open memo, None outside one


@contextmanager
def call_memo() -> Iterator[None]:
    """Open this thread's memo for the block; a nested block shares the outer one."""
    if getattr(_LOCAL, "memo", None) is not None:
        yield
        return
    _LOCAL.memo = {}
    try:
        yield
    finally:
        _LOCAL.memo = None


def current_memo() -> dict | None:
    """This thread's open memo (None outside a :func:`call_memo` block), to share with workers."""
    return getattr(_LOCAL, "memo", None)


def memo_open() -> bool:
    """True inside a :func:`call_memo` block on this thread."""
    return current_memo() is not None


@contextmanager
def joined_memo(memo: dict | None) -> Iterator[None]:
    """Use ``memo`` (another thread's :func:`current_memo`) as this thread's memo for the block."""
    prev = getattr(_LOCAL, "memo", None)
    _LOCAL.memo = memo
    try:
        yield
    finally:
        _LOCAL.memo = prev


def memoised(key: tuple, pins: tuple, fn: Callable[[], Any]) -> Any:
    """``fn()``, computed once per ``key`` within the open memo (every call without one).
    ``pins``: the objects whose ``id`` is in ``key``."""
    memo = getattr(_LOCAL, "memo", None)
    if memo is None:
        return fn()
    hit = memo.get(key)
    if hit is not None and len(hit[0]) == len(pins) and all(a is b for a, b in zip(hit[0], pins)):
        return hit[1]
    out = fn()
    memo[key] = (pins, out)
    return out

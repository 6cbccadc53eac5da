"""torch's CPU thread count for one block of work, restored after."""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch


@contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with torch's intra-op thread count ``n`` and restore the previous count
    after, on error too. The count is the calling thread's OpenMP setting, so a stage that
    pins its own count changes nothing for other code. ``None`` or 0 leaves the count as it is.

    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    prev = torch.get_num_threads()
    if not n or int(n) == prev:
        yield
        return
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(prev)

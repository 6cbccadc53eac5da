"""Shared pytest fixtures.

``shared_data``: the ``../shared/data`` folder beside the checkout (real YCB-V / LM-O frames
in BOP format); tests using it are skipped with a reason when it is absent (user machines).
"""
from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """``../shared/data/<parts>``, or skip the calling test when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} not present (../shared/data is only on development/CI machines)")
    return p


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips the test when absent."""
    return shared_path()

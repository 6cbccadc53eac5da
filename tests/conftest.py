"""Shared pytest fixtures.

``shared_data``: the ``../shared/data`` folder beside the checkout (real YCB-V / LM-O frames
in BOP format); tests using it are skipped with a reason when it is absent (user machines),
and fail when it is absent under CI (``CI`` set to true/1), so a CI run always checks the
real frames.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _under_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def shared_path(*parts: str) -> Path:
    """``../shared/data/<parts>``, or skip the calling test when it is absent (fail under CI)."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        if _under_ci():
            pytest.fail(f"{p} not present but CI is set: CI must run the real-data tests")
        pytest.skip(f"{p} not present (../shared/data is only on development/CI machines)")
    return p


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; skips the test when absent."""
    return shared_path()

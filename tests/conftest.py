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


class TurnedGT:
    """Test estimator: each instance's GT pose turned by ``turn(model)`` (an object-frame 4x4),
    the one pose a one-shot estimator would offer (e.g. a housing pocket-down where it lies
    pocket-up). Needs the generated ``sample`` whose GT it reads."""

    name = "turned-gt"
    needs_depth, needs_rgb = True, False

    def __init__(self, sample, turn) -> None:
        self.sample, self.turn = sample, turn

    def estimate(self, frame, instances, library):
        from cellpose6d.types import Hypothesis

        out = []
        for inst in instances:
            m = library[inst.obj_ids[0]]
            out.append(Hypothesis(m.name, self.sample.gt[inst.instance_id].T_cam_obj @ self.turn(m), 0.9,
                                  inst.instance_id, estimator=self.name))
        return out

"""ObjectModel and ObjectLibrary: what the pipeline knows about each part.

Everything in metres, object frame. Built-in parts, user-imported meshes and BOP
``models/`` folders all load into the same types (see ``cellpose6d.objects.library``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import trimesh

from ..errors import ModelError, UnknownObjectError


@dataclass
class ContinuousSymmetry:
    """Rotational symmetry about ``axis`` (unit 3-vector) through ``offset`` (m), BOP style."""

    axis: np.ndarray
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class GraspSet:
    """Parallel-jaw grasps in the object frame.

    T_obj_grasp: (G, 4, 4) gripper TCP poses; TCP convention: z = approach direction
    (from palm towards the part), x = jaw closing direction, origin midway between the
    finger tips. widths: (G,) jaw opening needed (m). scores: (G,) antipodal quality in [0, 1].
    """

    T_obj_grasp: np.ndarray
    widths: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.T_obj_grasp.shape[0])

    @classmethod
    def empty(cls) -> "GraspSet":
        return cls(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0))


@dataclass
class ObjectModel:
    """One rigid part.

    Attributes:
        name: library key (e.g. "hex_nut", or "obj_000005" for BOP folders).
        obj_id: integer id (BOP ``obj_id``).
        mesh: trimesh in metres, object frame.
        diameter: max vertex distance (m), BOP ``diameter``.
        symmetries_discrete: (S, 4, 4) object-frame transforms that leave the shape unchanged
            (identity not included), BOP ``symmetries_discrete``.
        symmetries_continuous: list of ContinuousSymmetry.
        keypoints: (K, 3) FPS keypoints on the surface (m); centre is keypoint_centre.
        grasps: GraspSet.
        points / normals: (N, 3) surface samples + unit normals, for ICP/verification.
        color: (3,) uint8 base colour used by the renderer.
        adds_symmetric: score with ADD-S under the ADD(-S) convention.
    """

    name: str
    obj_id: int
    mesh: trimesh.Trimesh
    diameter: float
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: list[ContinuousSymmetry] = field(default_factory=list)
    keypoints: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    grasps: GraspSet = field(default_factory=GraspSet.empty)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    color: np.ndarray = field(default_factory=lambda: np.array([160, 160, 170], dtype=np.uint8))
    adds_symmetric: bool = False

    def __post_init__(self) -> None:
        if self.mesh is None or len(self.mesh.vertices) == 0 or len(self.mesh.faces) == 0:
            raise ModelError(f"object {self.name!r}: mesh is empty; expected a triangle mesh")
        if not np.all(np.isfinite(self.mesh.vertices)):
            raise ModelError(f"object {self.name!r}: mesh has NaN/inf vertices")
        ext = float(np.max(self.mesh.extents))
        if ext > 5.0:
            raise ModelError(
                f"object {self.name!r}: mesh extent {ext:.1f} m is implausible; is it in millimetres? "
                "expected metres (use units='mm' when importing)"
            )
        if not np.isfinite(self.diameter) or self.diameter <= 0:
            raise ModelError(f"object {self.name!r}: diameter must be > 0 m, got {self.diameter}")

    @property
    def keypoint_centre(self) -> np.ndarray:
        """(3,) centre keypoint: the bounding-box centre (m)."""
        return np.asarray(self.mesh.bounds.mean(axis=0))

    @property
    def is_symmetric(self) -> bool:
        return len(self.symmetries_discrete) > 0 or len(self.symmetries_continuous) > 0


class ObjectLibrary:
    """Name -> ObjectModel, with lookup by integer BOP id too. Unknown keys raise UnknownObjectError."""

    def __init__(self, models: list[ObjectModel] | None = None, source: str = "") -> None:
        self._by_name: dict[str, ObjectModel] = {}
        self.source = source
        for m in models or []:
            self.add(m)

    def add(self, model: ObjectModel) -> None:
        if model.name in self._by_name:
            raise ModelError(f"object name {model.name!r} already in the library")
        if any(m.obj_id == model.obj_id for m in self._by_name.values()):
            raise ModelError(f"object id {model.obj_id} already in the library")
        self._by_name[model.name] = model

    def __getitem__(self, key: str | int) -> ObjectModel:
        if isinstance(key, (int, np.integer)):
            for m in self._by_name.values():
                if m.obj_id == int(key):
                    return m
            raise UnknownObjectError(f"object id {key} not in library (ids: {sorted(self.ids)})")
        if key in self._by_name:
            return self._by_name[key]
        raise UnknownObjectError(f"object {key!r} not in library (known: {sorted(self._by_name)})")

    def __contains__(self, key: object) -> bool:
        try:
            self[key]  # type: ignore[index]
            return True
        except UnknownObjectError:
            return False

    def __iter__(self) -> Iterator[ObjectModel]:
        return iter(self._by_name.values())

    def __len__(self) -> int:
        return len(self._by_name)

    @property
    def names(self) -> list[str]:
        return list(self._by_name)

    @property
    def ids(self) -> list[int]:
        return [m.obj_id for m in self._by_name.values()]

    def subset(self, names: list[str | int]) -> "ObjectLibrary":
        """A library of just these objects (names or ids); unknown ones raise."""
        return ObjectLibrary([self[n] for n in names], source=self.source)

"""Calibration boards: spec parsing, board geometry and corner detection.

Board specs (lengths in millimetres, as printed on the board):

* ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT[:legacy]`` -- OpenCV ChArUco board of COLS x ROWS
  squares; DICT is an ArUco dictionary name (``DICT_5X5_100`` or ``5X5_100``). ``legacy``
  selects the pre-4.6 OpenCV layout for boards with an even row count (calib.io boards use
  it); the wrong layout finds the markers but no corners.
* ``chessboard:COLSxROWS:SQUARE_MM`` -- plain chessboard of COLS x ROWS squares (so
  (COLS-1) x (ROWS-1) inner corners).

Board frame: origin at the board's top-left outer corner, x along the columns, y along the
rows, z into the board (OpenCV's convention); object points in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class BoardSpec:
    """A parsed board spec. ``square``/``marker`` in metres; ``cols``/``rows`` count squares."""

    kind: str  # "charuco" | "chessboard"
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = ""
    legacy: bool = False

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners of the full board."""
        return (self.cols - 1) * (self.rows - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        """Outer (width, height) of the squares' area in metres."""
        return self.cols * self.square, self.rows * self.square

    def corner_points(self) -> np.ndarray:
        """(n_corners, 3) float64 board-frame inner corners (m), id order (row-major, x fastest)."""
        j, i = np.mgrid[1:self.rows, 1:self.cols]
        pts = np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(i.size)], axis=1)
        return pts.astype(np.float64)

    def __str__(self) -> str:
        mm = lambda v: f"{v * 1000:g}"  # noqa: E731
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{mm(self.square)}"
        return (f"charuco:{self.cols}x{self.rows}:{mm(self.square)}:{mm(self.marker)}:{self.dictionary}"
                + (":legacy" if self.legacy else ""))


def parse_board(spec: str) -> BoardSpec:
    """Parse a board spec string (see module doc). Raises InputError saying what is expected."""
    expected = ("expected 'charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT' or 'chessboard:COLSxROWS:SQUARE_MM', "
                "e.g. 'charuco:8x6:30:22:DICT_5X5_100'")
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    if kind not in ("charuco", "chessboard"):
        raise InputError(f"board spec {spec!r}: unknown board kind {parts[0]!r}; {expected}")
    n_expected = 3 if kind == "chessboard" else 5
    legacy = kind == "charuco" and len(parts) == 6 and parts[5].lower() == "legacy"
    if len(parts) != n_expected and not legacy:
        raise InputError(f"board spec {spec!r}: {len(parts)} fields; {expected}")
    try:
        cols, rows = (int(x) for x in parts[1].lower().split("x"))
        square = float(parts[2]) / 1000.0
        marker = float(parts[3]) / 1000.0 if kind == "charuco" else 0.0
    except ValueError as e:
        raise InputError(f"board spec {spec!r}: {e}; {expected}") from e
    if cols < 3 or rows < 3:
        raise InputError(f"board spec {spec!r}: needs at least 3x3 squares, got {cols}x{rows}")
    if not (0.001 <= square <= 1.0):
        raise InputError(f"board spec {spec!r}: square {square * 1000:g} mm implausible; expected 1..1000 mm")
    dictionary = ""
    if kind == "charuco":
        if not (0 < marker < square):
            raise InputError(f"board spec {spec!r}: marker {marker * 1000:g} mm must be smaller than the square "
                             f"{square * 1000:g} mm")
        dictionary = parts[4].upper()
        if not dictionary.startswith("DICT_"):
            dictionary = "DICT_" + dictionary
        if not hasattr(cv2.aruco, dictionary):
            raise InputError(f"board spec {spec!r}: unknown ArUco dictionary {parts[4]!r}; expected e.g. DICT_5X5_100")
        n_markers = (cols * rows) // 2
        dict_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
        if n_markers > dict_size:
            raise InputError(f"board spec {spec!r}: {n_markers} markers but {dictionary} has only {dict_size}")
    return BoardSpec(kind, cols, rows, square, marker, dictionary, legacy)


def charuco_board(b: BoardSpec) -> "cv2.aruco.CharucoBoard":
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, b.dictionary))
    board = cv2.aruco.CharucoBoard((b.cols, b.rows), b.square, b.marker, d)
    board.setLegacyPattern(b.legacy)
    return board


def board_texture(b: BoardSpec, px_per_square: int) -> np.ndarray:
    """(rows*px, cols*px) uint8 image of the board's squares area (white = 255), pixel (i, j)
    covering board coordinates [j, j+1) x [i, i+1) / px_per_square squares."""
    W, H = b.cols * px_per_square, b.rows * px_per_square
    if b.kind == "charuco":
        return charuco_board(b).generateImage((W, H), marginSize=0, borderBits=1)
    j, i = np.mgrid[0:b.rows, 0:b.cols]
    squares = np.where((i + j) % 2 == 0, 0, 255).astype(np.uint8)  # black top-left square
    return np.kron(squares, np.ones((px_per_square, px_per_square), np.uint8))


@dataclass
class Detection:
    """Corners found in one image: ``ids`` (N,) int into ``BoardSpec.corner_points()``,
    ``image_points`` (N, 2) float64 pixels, ``object_points`` (N, 3) float64 metres."""

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray


class BoardDetector:
    """Finds the board's inner corners in grey or colour images.

    ``min_corners``: fewer corners than this (or collinear ones) count as "board not found":
    such a view constrains neither the intrinsics nor a PnP pose.
    """

    def __init__(self, spec: BoardSpec | str, min_corners: int = 8) -> None:
        self.spec = parse_board(spec) if isinstance(spec, str) else spec
        self.min_corners = int(min_corners)
        self._corners = self.spec.corner_points()
        if self.spec.kind == "charuco":
            self._board = charuco_board(self.spec)
            self._detector = cv2.aruco.CharucoDetector(self._board)

    def detect(self, image: np.ndarray) -> Detection | None:
        """Corners in ``image`` ((H, W) or (H, W, 3) uint8), or None when the board is not found."""
        img = np.asarray(image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise InputError(f"calibration image must be (H, W) or (H, W, 3) uint8, got {img.shape} {img.dtype}")
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if self.spec.kind == "charuco":
            corners, ids, _, _ = self._detector.detectBoard(gray)
            if ids is None or len(ids) < self.min_corners:
                return None
            ids = ids.reshape(-1).astype(np.int64)
            if self._board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
                return None
            pts = corners.reshape(-1, 2).astype(np.float64)
        else:
            pattern = (self.spec.cols - 1, self.spec.rows - 1)
            ok, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_ACCURACY)
            if not ok:
                return None
            pts = corners.reshape(-1, 2).astype(np.float64)
            ids = np.arange(len(pts), dtype=np.int64)
            pts = _orient_chessboard(pts, pattern)
        order = np.argsort(ids)
        ids, pts = ids[order], pts[order]
        return Detection(ids, pts, self._corners[ids])


def _orient_chessboard(pts: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """A chessboard is symmetric under a 180 degree turn: OpenCV may return the corners from
    either end. Choose the order whose first corner is nearest the image's top-left so that
    a board seen upright keeps a stable frame (the pose is then known up to that symmetry)."""
    if np.sum(pts[0]) > np.sum(pts[-1]):
        return pts[::-1].copy()
    return pts

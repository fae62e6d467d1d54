"""Calibration targets: parse a board spec and find the board in an image.

Specs (all lengths in mm):

* ``chessboard:COLSxROWS:SQUARE`` -- inner corners (e.g. ``chessboard:9x6:25``);
* ``charuco:COLSxROWS:SQUARE:MARKER:DICT`` -- squares, square and marker sizes, ArUco dictionary
  (e.g. ``charuco:5x7:40:20:DICT_6X6_250``).

:meth:`Board.detect` returns a :class:`BoardView`: the board points it found, (N, 3) mm in the
board frame (Z = 0 plane), their sub-pixel image positions (N, 2) px and their ids (N,) (corner
index on the board, so views with a partly seen ChArUco board can still be matched).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from cagecap.core.errors import CalibrationError

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


@dataclass(frozen=True)
class BoardView:
    """One detection: ``obj`` (N, 3) mm board frame, ``img`` (N, 2) px raw image, ``ids`` (N,) int."""

    obj: np.ndarray
    img: np.ndarray
    ids: np.ndarray

    @property
    def count(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class Board:
    """A planar target.  ``kind`` is ``chessboard`` or ``charuco``."""

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float = 0.0
    dictionary: str = ""
    spec: str = ""
    _cache: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def points(self) -> np.ndarray:
        """(N, 3) mm: every corner of the board in the board frame, indexed by corner id."""
        if self.kind == "chessboard":
            g = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2).astype(np.float64)
            return np.hstack([g * self.square_mm, np.zeros((g.shape[0], 1))])
        return np.asarray(self._charuco()[0].getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def min_corners(self) -> int:
        """Fewest corners a view needs to be used (all of a chessboard; 6 of a ChArUco board)."""
        return self.cols * self.rows if self.kind == "chessboard" else 6

    def _charuco(self) -> tuple[Any, Any]:
        if "det" not in self._cache:
            dic = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
            board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, dic)
            self._cache["board"] = board
            self._cache["det"] = cv2.aruco.CharucoDetector(board)
        return self._cache["board"], self._cache["det"]

    def detect(self, image: np.ndarray) -> BoardView | None:
        """HxW or HxWx3 8-bit image -> the board's corners, or None when not found (or too few)."""
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if gray.dtype != np.uint8:
            gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        if self.kind == "chessboard":
            return self._detect_chessboard(gray)
        return self._detect_charuco(gray)

    def _detect_chessboard(self, gray: np.ndarray) -> BoardView | None:
        size = (self.cols, self.rows)
        found, corners = cv2.findChessboardCorners(
            gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        # the window must stay inside a square: half the smallest corner spacing, at most 11 px
        c = corners.reshape(-1, 2)
        spacing = float(np.min(np.linalg.norm(np.diff(c.reshape(self.rows, self.cols, 2), axis=1), axis=2)))
        win = int(np.clip(spacing * 0.4, 2, 11))
        corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), _SUBPIX_CRITERIA)
        ids = np.arange(self.cols * self.rows)
        return BoardView(self.points, corners.reshape(-1, 2).astype(np.float64), ids)

    def _detect_charuco(self, gray: np.ndarray) -> BoardView | None:
        _, det = self._charuco()
        cc, ci, _, _ = det.detectBoard(gray)
        if cc is None or ci is None or len(ci) < self.min_corners:
            return None
        ids = np.asarray(ci, dtype=np.int64).reshape(-1)
        return BoardView(self.points[ids], np.asarray(cc, dtype=np.float64).reshape(-1, 2), ids)


def parse_board(spec: str) -> Board:
    """``chessboard:9x6:25`` or ``charuco:5x7:40:20:DICT_6X6_250`` -> :class:`Board`."""
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    usage = "use chessboard:COLSxROWS:SQUARE_MM or charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT"
    try:
        cols, rows = (int(x) for x in parts[1].lower().split("x"))
        square = float(parts[2])
    except (IndexError, ValueError) as exc:
        raise CalibrationError(f"board spec {spec!r}: {usage}") from exc
    if cols < 2 or rows < 2 or square <= 0:
        raise CalibrationError(f"board spec {spec!r}: need at least 2x2 and a positive square size")
    if kind == "chessboard":
        if len(parts) != 3:
            raise CalibrationError(f"board spec {spec!r}: {usage}")
        return Board("chessboard", cols, rows, square, spec=spec)
    if kind == "charuco":
        if len(parts) != 5:
            raise CalibrationError(f"board spec {spec!r}: {usage}")
        try:
            marker = float(parts[3])
        except ValueError as exc:
            raise CalibrationError(f"board spec {spec!r}: marker size {parts[3]!r} is not a number") from exc
        dic = parts[4].upper()
        if not dic.startswith("DICT_") or not hasattr(cv2.aruco, dic):
            raise CalibrationError(f"board spec {spec!r}: unknown ArUco dictionary {parts[4]!r} "
                                   "(e.g. DICT_4X4_50, DICT_6X6_250)")
        if not 0 < marker < square:
            raise CalibrationError(f"board spec {spec!r}: the marker must be smaller than the square")
        return Board("charuco", cols, rows, square, marker, dic, spec=spec)
    raise CalibrationError(f"board spec {spec!r}: unknown board type {parts[0]!r}; {usage}")

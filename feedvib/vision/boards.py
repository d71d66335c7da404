"""Calibration boards: chessboard and ChArUco, their detection and their printable image.

Board coordinates are millimetres on the board, X to the right, Y down, Z = 0 on the board.

* ``chessboard``: ``cols`` × ``rows`` **inner** corners, the first inner corner at the origin;
  found with ``findChessboardCorners`` (with the fast check, so views without a board are
  rejected quickly) and refined with ``cornerSubPix`` (the saddle-point refinement is unbiased
  by blur).
* ``charuco``: ``cols`` × ``rows`` **squares** with ArUco markers in the white squares, the
  board's outer top-left corner at the origin (OpenCV's convention); found with the OpenCV ≥ 4.7
  ``CharucoDetector``, which refines the corners to sub-pixel precision. A partly visible
  ChArUco board still gives usable corners.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from feedvib.errors import ConfigError

BoardKind = Literal["chessboard", "charuco"]

MIN_CHARUCO_CORNERS = 8
"""Fewest ChArUco corners that make a view usable (the pose needs a spread of points)."""


@dataclass(frozen=True)
class Board:
    """A calibration board.

    :param kind: ``chessboard`` or ``charuco``.
    :param cols: chessboard: inner corners along X; ChArUco: squares along X.
    :param rows: chessboard: inner corners along Y; ChArUco: squares along Y.
    :param square_mm: side of one square, mm.
    :param marker_mm: ChArUco only: side of the markers, mm (default 0.75 × square).
    :param dictionary: ChArUco only: OpenCV predefined ArUco dictionary.
    :param legacy: ChArUco only: the layout of boards made with OpenCV before 4.6 (it differs
        for an even number of rows).
    """

    kind: BoardKind = "chessboard"
    cols: int = 9
    rows: int = 6
    square_mm: float = 25.0
    marker_mm: float | None = None
    dictionary: str = "DICT_5X5_100"
    legacy: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("chessboard", "charuco"):
            raise ConfigError(f"board must be 'chessboard' or 'charuco', got {self.kind!r}")
        least = 2 if self.kind == "chessboard" else 3
        if self.cols < least or self.rows < least:
            raise ConfigError(f"a {self.kind} board needs at least {least}×{least} "
                              f"{'inner corners' if self.kind == 'chessboard' else 'squares'}")
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise ConfigError(f"--square-mm must be positive, got {self.square_mm}")
        if self.kind == "charuco":
            if not 0 < self.marker_side_mm < self.square_mm:
                raise ConfigError(f"--marker-mm must be between 0 and the square size "
                                  f"({self.square_mm}), got {self.marker_side_mm}")
            code = getattr(cv2.aruco, self.dictionary, None)
            if not isinstance(code, int):
                raise ConfigError(f"unknown ArUco dictionary {self.dictionary!r}; "
                                  f"use one like DICT_5X5_100")

    @property
    def marker_side_mm(self) -> float:
        """Marker side of a ChArUco board, mm."""
        return self.marker_mm if self.marker_mm is not None else 0.75 * self.square_mm

    @property
    def squares(self) -> tuple[int, int]:
        """Squares along X and Y."""
        if self.kind == "chessboard":
            return self.cols + 1, self.rows + 1
        return self.cols, self.rows

    @property
    def origin_offset_mm(self) -> float:
        """Distance from the outer top-left corner of the squares to the board origin, mm."""
        return self.square_mm if self.kind == "chessboard" else 0.0

    @functools.cached_property
    def _charuco(self) -> tuple[cv2.aruco.CharucoBoard, cv2.aruco.CharucoDetector]:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm,
                                       self.marker_side_mm, dictionary)
        board.setLegacyPattern(self.legacy)
        return board, cv2.aruco.CharucoDetector(board)

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV ChArUco board object (made once per board)."""
        return self._charuco[0]

    def object_points(self) -> np.ndarray:
        """Board coordinates (N, 3) float32 of all its corners, mm."""
        if self.kind == "charuco":
            return np.asarray(self.charuco_board().getChessboardCorners(), np.float32)
        gx, gy = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)]) * [
            self.square_mm, self.square_mm, 1.0]
        return pts.astype(np.float32)

    def describe(self) -> str:
        """One-line description, e.g. ``chessboard 9x6 inner corners, 25 mm``."""
        if self.kind == "chessboard":
            return f"chessboard {self.cols}x{self.rows} inner corners, {self.square_mm:g} mm"
        return (f"charuco {self.cols}x{self.rows} squares, {self.square_mm:g} mm, markers "
                f"{self.marker_side_mm:g} mm {self.dictionary}{' (legacy)' if self.legacy else ''}")

    # --- detection ------------------------------------------------------------------------

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Corners of the board in a grey image: (object points (N, 3), image points (N, 2)).

        :returns: ``None`` when the board is not found (or too little of it for ChArUco).
        """
        if self.kind == "chessboard":
            return self._detect_chessboard(gray)
        return self._detect_charuco(gray)

    def _detect_chessboard(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        size = (self.cols, self.rows)
        flags = (cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
                 + cv2.CALIB_CB_FAST_CHECK)
        found, corners = cv2.findChessboardCorners(gray, size, None, flags)
        if not found:
            return None
        pts = np.asarray(corners, np.float32).reshape(-1, 2)
        half = _subpix_half_window(pts, self.cols)
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        pts = cv2.cornerSubPix(gray, pts.reshape(-1, 1, 2), (half, half), (-1, -1),
                               criteria).reshape(-1, 2)
        return self.object_points(), pts

    def _detect_charuco(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        corners, ids, _, _ = self._charuco[1].detectBoard(gray)
        if corners is None or ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            return None
        obj, img = self.charuco_board().matchImagePoints(corners, ids)
        obj = np.asarray(obj, np.float32).reshape(-1, 3)
        img = np.asarray(img, np.float32).reshape(-1, 2)
        # ChArUco corners are chessboard saddle points: refine them like a chessboard's, with
        # a window sized to the board in the image (the detector's default window is fixed)
        # that stays clear of the markers next to the corner.
        spacing = _charuco_spacing_px(obj, img, self.square_mm)
        gap_px = spacing * (self.square_mm - self.marker_side_mm) / (2 * self.square_mm)
        half = int(max(2, min(11, math.floor(0.9 * gap_px))))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        img = cv2.cornerSubPix(gray, img.reshape(-1, 1, 2).copy(), (half, half), (-1, -1),
                               criteria).reshape(-1, 2)
        # Corners all on one line fix no pose: demand a spread in both board directions.
        if np.ptp(obj[:, 0]) < self.square_mm or np.ptp(obj[:, 1]) < self.square_mm:
            return None
        return obj, img

    # --- the printable pattern ------------------------------------------------------------

    def image(self, px_per_mm: float, margin_mm: float | None = None) -> tuple[np.ndarray, float]:
        """The board as an 8-bit image with a white margin.

        :param px_per_mm: resolution, pixels per mm.
        :param margin_mm: white border around the squares, mm (default: one square).
        :returns: (image, offset_mm): board coordinate (X and Y) of the image's top-left edge,
            mm, so that board point X sits at image pixel ``(X - offset_mm) * px_per_mm - 0.5``.
        """
        margin_mm = self.square_mm if margin_mm is None else margin_mm
        nx, ny = self.squares
        w_px = int(round(nx * self.square_mm * px_per_mm))
        h_px = int(round(ny * self.square_mm * px_per_mm))
        if self.kind == "charuco":
            squares = self.charuco_board().generateImage((w_px, h_px), marginSize=0,
                                                         borderBits=1)
        else:
            cell = self.square_mm * px_per_mm
            xs = (np.arange(w_px) // cell).astype(int)
            ys = (np.arange(h_px) // cell).astype(int)
            black = (xs[None, :] + ys[:, None]) % 2 == 0
            squares = np.where(black, 0, 255).astype(np.uint8)
        m = int(round(margin_mm * px_per_mm))
        out = np.full((h_px + 2 * m, w_px + 2 * m), 255, np.uint8)
        out[m:m + h_px, m:m + w_px] = squares
        return out, -(m / px_per_mm) - self.origin_offset_mm


def _subpix_half_window(points: np.ndarray, cols: int) -> int:
    """Half-size of the cornerSubPix window: under half the distance between neighbours."""
    grid = points.reshape(-1, cols, 2)
    along = np.linalg.norm(np.diff(grid, axis=1), axis=2)
    spacing = float(np.median(along)) if along.size else 10.0
    return int(max(2, min(11, math.floor(0.4 * spacing))))


def _charuco_spacing_px(obj: np.ndarray, img: np.ndarray, square_mm: float) -> float:
    """Median image distance between ChArUco corners one square apart, px."""
    d_obj = np.linalg.norm(obj[:, None, :2] - obj[None, :, :2], axis=2)
    d_img = np.linalg.norm(img[:, None] - img[None, :], axis=2)
    near = np.isclose(d_obj, square_mm, rtol=1e-3)
    return float(np.median(d_img[near])) if near.any() else 10.0

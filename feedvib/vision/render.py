"""Synthetic calibration images: a board seen by a camera with known intrinsics and distortion.

Used by the tests (calibration must recover the truth) and by ``feedvib camera
render-calibration`` / ``make demo``. Each view puts the board at a random pose that keeps it
inside the image, spread so that the views together cover the frame. Every image sample is
traced exactly: pixel → undistorted ray (the model's distortion) → intersection with the board
plane → board texture. Pixels are integrated over 3 × 3 sub-samples of a pre-filtered texture,
then blurred slightly (optics) and given sensor noise, so corners land at sub-pixel positions
the way they do in a real camera.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from feedvib.errors import ConfigError, OutputError
from feedvib.vision.boards import Board
from feedvib.vision.camera_model import CameraModel, _rodrigues

_SUPERSAMPLE = 3
_TEXTURE_PX_PER_MM = 8.0


@dataclass(frozen=True)
class BoardView:
    """One rendered view and its true pose."""

    image: np.ndarray
    """(H, W) uint8 image."""
    rvec: np.ndarray
    """Board → camera rotation vector."""
    tvec: np.ndarray
    """Board origin in the camera frame, mm."""


class BoardRenderer:
    """Renders views of a board under a camera model.

    :param model: the camera (intrinsics and distortion are used).
    :param board: the board.
    :param noise_gray: sensor noise, grey levels (standard deviation).
    :param blur_px: optical blur, px (Gaussian sigma).
    """

    def __init__(self, model: CameraModel, board: Board, noise_gray: float = 1.5,
                 blur_px: float = 0.6) -> None:
        self.model = model
        self.board = board
        self.noise_gray = noise_gray
        self.blur_px = blur_px
        self._rays = np.dstack(model.ray_grid(_SUPERSAMPLE))
        texture, self._tex_offset_mm = board.image(_TEXTURE_PX_PER_MM)
        # Print contrast of a real board (not pure black and white), and a little filtering
        # so that bilinear sampling of the texture does not alias.
        tex = 30.0 + texture.astype(np.float32) * (200.0 / 255.0)
        self._texture = cv2.GaussianBlur(tex, (0, 0), 0.7)

    def board_outline_mm(self) -> np.ndarray:
        """Corners (4, 2) of the printed board (with its margin), board mm."""
        h, w = self._texture.shape
        lo = self._tex_offset_mm
        return np.array([[lo, lo], [lo + w / _TEXTURE_PX_PER_MM, lo],
                         [lo + w / _TEXTURE_PX_PER_MM, lo + h / _TEXTURE_PX_PER_MM],
                         [lo, lo + h / _TEXTURE_PX_PER_MM]])

    def render(self, rvec: np.ndarray, tvec: np.ndarray, rng: np.random.Generator,
               background: float = 90.0) -> np.ndarray:
        """One view of the board at pose (rvec, tvec)."""
        r = _rodrigues(rvec)
        h = np.column_stack([r[:, 0], r[:, 1], np.asarray(tvec, float).reshape(3)])
        # Normalised ray → board mm (inverse homography) → texture pixel, as one 3×3 map.
        s = _TEXTURE_PX_PER_MM
        to_texture = np.array([[s, 0.0, -self._tex_offset_mm * s - 0.5],
                               [0.0, s, -self._tex_offset_mm * s - 0.5], [0.0, 0.0, 1.0]])
        maps = cv2.perspectiveTransform(self._rays, to_texture @ np.linalg.inv(h))
        # (With tilts ≤ 35° and this field of view no ray meets the plane behind the camera.)
        sampled = cv2.remap(self._texture, maps, None, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=background)
        w, hgt = self.model.image_size
        image = cv2.resize(sampled, (w, hgt), interpolation=cv2.INTER_AREA)
        if self.blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), self.blur_px)
        image += rng.normal(0.0, self.noise_gray, image.shape).astype(np.float32)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)

    def squares_outline_mm(self) -> np.ndarray:
        """Corners (4, 2) of the board's squares (without the white margin), board mm."""
        nx, ny = self.board.squares
        lo = -self.board.origin_offset_mm
        sq = self.board.square_mm
        return np.array([[lo, lo], [lo + nx * sq, lo], [lo + nx * sq, lo + ny * sq],
                         [lo, lo + ny * sq]])

    def random_pose(self, rng: np.random.Generator, target_px: tuple[float, float],
                    tries: int = 100, span: tuple[float, float] = (0.45, 0.8)
                    ) -> tuple[np.ndarray, np.ndarray]:
        """A pose whose board centre lands near ``target_px`` with all squares in view.

        :param span: range of the board's size in the image as a fraction of its diagonal.

        Targets that admit no such pose are moved towards the image centre.
        """
        m = self.model
        centre_px = np.array([m.cx, m.cy])
        for shrink in (1.0, 0.8, 0.6, 0.4, 0.2, 0.0):
            target = centre_px + shrink * (np.asarray(target_px, float) - centre_px)
            pose = self._try_poses(rng, (float(target[0]), float(target[1])), tries, span)
            if pose is not None:
                return pose
        raise ConfigError("the board is too large to fit into the image at any pose; "
                          "use fewer or smaller squares")

    def _try_poses(self, rng: np.random.Generator, target_px: tuple[float, float],
                   tries: int, span_range: tuple[float, float]
                   ) -> tuple[np.ndarray, np.ndarray] | None:
        m = self.model
        outline = self.squares_outline_mm()
        center = outline.mean(axis=0)
        diag = float(np.linalg.norm(outline[2] - outline[0]))
        for _ in range(tries):
            tilt = np.radians(rng.uniform(-35, 35, size=2))
            roll = math.radians(rng.uniform(-20, 20))
            rvec = np.array([tilt[0], tilt[1], roll])
            # Distance so that the board spans the wanted share of the image diagonal.
            span = rng.uniform(*span_range) * math.hypot(m.image_width, m.image_height)
            z = m.fx * diag / span
            ray = m.undistort_points(np.array([target_px]))[0]
            r = _rodrigues(rvec)
            c3 = r @ np.array([center[0], center[1], 0.0])
            tvec = z * np.array([ray[0], ray[1], 1.0]) - c3
            corners = np.column_stack([outline, np.zeros(4)])
            cam = corners @ r.T + tvec
            if np.any(cam[:, 2] <= 0):
                continue
            px, _ = cv2.projectPoints(corners, rvec, tvec, m.camera_matrix, m.distortion)
            px = px.reshape(-1, 2)
            if (px[:, 0].min() > 2 and px[:, 1].min() > 2 and px[:, 0].max() < m.image_width - 3
                    and px[:, 1].max() < m.image_height - 3):
                return rvec, tvec
        return None


def render_calibration_set(out_dir: str | Path, board: Board, model: CameraModel | None = None,
                           views: int = 20, seed: int = 0, blank_views: int = 0,
                           noise_gray: float = 1.5) -> dict[str, object]:
    """Write ``views`` PNG images of ``board`` (plus ``blank_views`` without it) and the truth.

    Files: ``view_000.png`` …, ``blank_000.png`` …, ``truth.yaml`` (the true camera model,
    FileStorage) and ``poses.json`` (true board poses). Board centres are spread over a grid
    so that the set covers the whole image.

    :param out_dir: the folder (created if missing).
    :param board: the board to show.
    :param model: the true camera (default: :meth:`CameraModel.default`).
    :param views: number of views with the board.
    :param seed: random seed of poses and noise.
    :param blank_views: number of views without any board (to exercise rejection).
    :param noise_gray: sensor noise, grey levels.
    :returns: summary dict (folder, files, true intrinsics).
    :raises OutputError: the folder cannot be written.
    """
    if views < 1 or blank_views < 0:
        raise ConfigError(f"--views must be ≥ 1 and --blank ≥ 0, got {views} and {blank_views}")
    model = model or CameraModel.default()
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create {out}: {exc.strerror}") from None
    rng = np.random.default_rng(seed)
    renderer = BoardRenderer(model, board, noise_gray=noise_gray)
    # Targets on a 3 × 3 grid (plus jitter) so that corners reach every part of the image.
    grid = [(fx, fy) for fy in (0.3, 0.5, 0.7) for fx in (0.3, 0.5, 0.7)]
    files: list[str] = []
    poses = []
    for k in range(views):
        gx, gy = grid[k % len(grid)]
        target = ((gx + rng.uniform(-0.08, 0.08)) * model.image_width,
                  (gy + rng.uniform(-0.08, 0.08)) * model.image_height)
        rvec, tvec = renderer.random_pose(rng, target)
        image = renderer.render(rvec, tvec, rng)
        name = f"view_{k:03d}.png"
        _write_png(out / name, image)
        files.append(name)
        poses.append({"file": name, "rvec": rvec.tolist(), "tvec": tvec.tolist()})
    for k in range(blank_views):
        image = np.clip(90 + rng.normal(0, noise_gray, (model.image_height, model.image_width)),
                        0, 255).astype(np.uint8)
        name = f"blank_{k:03d}.png"
        _write_png(out / name, image)
        files.append(name)
    model.save(out / "truth.yaml")
    (out / "poses.json").write_text(json.dumps({"board": board.describe(), "views": poses},
                                               indent=2))
    return {"folder": str(out), "files": files, "views": views, "blank_views": blank_views,
            "board": board.describe(), "truth": str(out / "truth.yaml"),
            "fx": model.fx, "fy": model.fy, "cx": model.cx, "cy": model.cy,
            "distortion": model.distortion.tolist()}


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OutputError(f"cannot write {path}; check the folder is writable")

"""The camera model: pinhole intrinsics, lens distortion and the pose of the measurement plane.

A :class:`CameraModel` is what ``feedvib calibrate`` produces and what the deflection tracker
needs to turn marker corners (pixels) into millimetres on the plane where the structure moves.
It is stored in OpenCV's FileStorage YAML with the key names of OpenCV's own calibration sample
(``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``,
``avg_reprojection_error``) so that ``cv2.FileStorage`` and other tools read it, plus feedvib's
keys for the measurement plane (``mm_per_px``, ``plane_rvec``, ``plane_tvec``).

Conventions: OpenCV's. Pixel centres sit at integer coordinates; the camera frame has x to the
right, y down and z along the optical axis; the plane pose maps plane coordinates (X, Y, 0) in
mm into the camera frame, ``X_cam = R(plane_rvec) @ X_plane + plane_tvec``. The plane's X axis
is the direction of the feed axis, so a deflection is a displacement along plane X.

``cv2`` is imported inside the functions that need it so that importing this module is cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from feedvib.errors import InputError, OutputError


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (closed form, so no cv2 is needed)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics, distortion and (optionally) the measurement plane of one camera.

    :param camera_matrix: 3×3 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, px.
    :param distortion: OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3, ...])``.
    :param image_width: image width, px.
    :param image_height: image height, px.
    :param avg_reprojection_error: RMS reprojection error of the calibration, px (0 if unknown).
    :param mm_per_px: scale on the measurement plane near the image centre, mm per pixel, or
        ``None`` when no plane was measured.
    :param plane_rvec: rotation vector of the measurement plane's pose (plane → camera).
    :param plane_tvec: translation of the plane's origin in the camera frame, mm.
    """

    camera_matrix: np.ndarray
    distortion: np.ndarray
    image_width: int
    image_height: int
    avg_reprojection_error: float = 0.0
    mm_per_px: float | None = None
    plane_rvec: np.ndarray | None = None
    plane_tvec: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict, compare=False)
    """Free-form metadata stored alongside (board, views used, ...); scalars and strings."""

    def __post_init__(self) -> None:
        k = np.asarray(self.camera_matrix, dtype=np.float64).reshape(3, 3)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "camera_matrix", k)
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "image_width", int(self.image_width))
        object.__setattr__(self, "image_height", int(self.image_height))
        if self.plane_rvec is not None:
            object.__setattr__(self, "plane_rvec",
                               np.asarray(self.plane_rvec, dtype=np.float64).reshape(3))
        if self.plane_tvec is not None:
            object.__setattr__(self, "plane_tvec",
                               np.asarray(self.plane_tvec, dtype=np.float64).reshape(3))
        if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0):
            raise InputError("camera_matrix must be finite with positive fx and fy")
        if d.size not in (4, 5, 8, 12, 14):
            raise InputError(
                f"distortion_coefficients must have 4, 5, 8, 12 or 14 values, got {d.size}")
        if self.image_width <= 0 or self.image_height <= 0:
            raise InputError("image_width and image_height must be positive")

    # --- the reference camera -----------------------------------------------------------

    @classmethod
    def default(cls) -> CameraModel:
        """The virtual rig's camera: 640×480, f = 800 px, mild barrel distortion.

        Mounted on the carriage 100 mm in front of the measurement plane, looking straight at
        it, so the scale is 0.125 mm/px and the plane's X axis (the feed axis) runs along the
        image x axis.
        """
        k = np.array([[800.0, 0.0, 324.0], [0.0, 800.0, 236.0], [0.0, 0.0, 1.0]])
        dist = np.array([-0.12, 0.06, 0.0004, -0.0003, 0.0])
        return cls(k, dist, 640, 480, 0.0, mm_per_px=100.0 / 800.0,
                   plane_rvec=np.zeros(3), plane_tvec=np.array([0.0, 0.0, 100.0]),
                   extra={"source": "virtual rig camera (feedvib CameraModel.default)"})

    # --- views on the numbers -----------------------------------------------------------

    @property
    def fx(self) -> float:
        """Focal length along x, px."""
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        """Focal length along y, px."""
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        """Principal point x, px."""
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        """Principal point y, px."""
        return float(self.camera_matrix[1, 2])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in px, the order OpenCV functions take."""
        return (self.image_width, self.image_height)

    @property
    def has_plane(self) -> bool:
        """True when the pose of the measurement plane is known."""
        return self.plane_rvec is not None and self.plane_tvec is not None

    def plane_rotation(self) -> np.ndarray:
        """3×3 rotation of the plane pose (plane → camera)."""
        if self.plane_rvec is None:
            raise InputError("the camera model has no measurement plane; "
                             "run feedvib calibrate with --plane-image")
        return _rodrigues(self.plane_rvec)

    def plane_homography_inv(self) -> np.ndarray:
        """3×3 map from normalised image coordinates to plane coordinates (homogeneous)."""
        cached = self.__dict__.get("_plane_h_inv")
        if cached is None:
            r = self.plane_rotation()
            h = np.column_stack([r[:, 0], r[:, 1], self.plane_tvec])
            cached = np.linalg.inv(h)
            object.__setattr__(self, "_plane_h_inv", cached)
        return cached

    def with_plane(self, rvec: np.ndarray, tvec: np.ndarray, mm_per_px: float) -> CameraModel:
        """A copy with the measurement plane set."""
        return replace(self, plane_rvec=np.asarray(rvec, float).reshape(3),
                       plane_tvec=np.asarray(tvec, float).reshape(3), mm_per_px=float(mm_per_px))

    # --- geometry -------------------------------------------------------------------------

    def undistort_points(self, points_px: np.ndarray) -> np.ndarray:
        """Normalised, undistorted image coordinates (x/z, y/z) of pixel points (N, 2)."""
        import cv2

        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
        # Iterate to convergence: the default (5 fixed iterations) leaves an error of a
        # hundredth of a pixel towards the corners, as large as the tracker's resolution.
        criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        out = cv2.undistortPoints(pts, self.camera_matrix, self.distortion, None, None, None,
                                  criteria)
        return out.reshape(-1, 2)

    def ray_grid(self, supersample: int = 1, step_px: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted coordinates (x/z, y/z) of a dense grid of image samples.

        Sample (i, j) sits at pixel ``((j + 0.5) / s - 0.5, (i + 0.5) / s - 0.5)`` for
        ``s = supersample``: the centres of an s × s split of every pixel. The iterative
        undistortion runs on a grid every ``step_px`` pixels and is interpolated bicubically
        (distortion is smooth; the error is far below a thousandth of a pixel), which makes
        this cheap enough to run for every renderer.

        :returns: (x, y) float32 arrays of shape (H·s, W·s).
        """
        from scipy.interpolate import RectBivariateSpline

        w, h, s = self.image_width, self.image_height, int(supersample)
        gu = np.arange(-step_px, w + 2 * step_px, step_px, dtype=np.float64)
        gv = np.arange(-step_px, h + 2 * step_px, step_px, dtype=np.float64)
        uu, vv = np.meshgrid(gu, gv)
        norm = self.undistort_points(np.column_stack([uu.ravel(), vv.ravel()]))
        su = (np.arange(w * s) + 0.5) / s - 0.5
        sv = (np.arange(h * s) + 0.5) / s - 0.5
        # (cv2.remap would quantise the interpolation to 1/32 of a grid step: too coarse.)
        out = []
        for k in range(2):
            spline = RectBivariateSpline(gv, gu, norm[:, k].reshape(uu.shape), kx=3, ky=3)
            out.append(spline(sv, su).astype(np.float32))
        return out[0], out[1]

    def pixels_to_plane(self, points_px: np.ndarray) -> np.ndarray:
        """Plane coordinates (X, Y) in mm of pixel points (N, 2) seen on the measurement plane.

        Undistorts, then intersects each pixel's ray with the plane (an exact homography for a
        plane), so perspective and lens distortion do not bias the measurement.
        """
        return self.normalized_to_plane(self.undistort_points(points_px))

    def normalized_to_plane(self, norm: np.ndarray) -> np.ndarray:
        """Plane coordinates (X, Y) in mm of normalised undistorted image points (N, 2)."""
        norm = np.asarray(norm, dtype=np.float64).reshape(-1, 2)
        if self.has_plane:
            inv = self.plane_homography_inv()
            homog = norm @ inv[:, :2].T + inv[:, 2]
            return homog[:, :2] / homog[:, 2:3]
        if self.mm_per_px is None:
            raise InputError("the camera model has no measurement-plane scale; "
                             "run feedvib calibrate with --plane-image")
        # Without a pose: a fronto-parallel plane at the scale measured at the image centre.
        return norm * self.fx * self.mm_per_px

    def normalized_to_pixels(self, norm: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2), with distortion, of normalised undistorted points (N, 2)."""
        import cv2

        norm = np.asarray(norm, dtype=np.float64).reshape(-1, 2)
        rays = np.column_stack([norm, np.ones(len(norm))])
        px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.camera_matrix,
                                  self.distortion)
        return px.reshape(-1, 2)

    def project_plane_points(self, plane_mm: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of plane points (N, 2) in mm, with distortion."""
        import cv2

        pts = np.asarray(plane_mm, dtype=np.float64).reshape(-1, 2)
        obj = np.column_stack([pts, np.zeros(len(pts))])
        img, _ = cv2.projectPoints(obj, self.plane_rvec, self.plane_tvec, self.camera_matrix,
                                   self.distortion)
        return img.reshape(-1, 2)

    # --- persistence ----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (for MCAP metadata and ``--json``)."""
        out: dict[str, Any] = {
            "camera_matrix": self.camera_matrix.tolist(),
            "distortion_coefficients": self.distortion.tolist(),
            "image_width": self.image_width,
            "image_height": self.image_height,
            "avg_reprojection_error": float(self.avg_reprojection_error),
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "mm_per_px": self.mm_per_px,
            "plane_rvec": None if self.plane_rvec is None else self.plane_rvec.tolist(),
            "plane_tvec": None if self.plane_tvec is None else self.plane_tvec.tolist(),
        }
        out.update(self.extra)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraModel:
        """Inverse of :meth:`to_dict`."""
        known = {"camera_matrix", "distortion_coefficients", "image_width", "image_height",
                 "avg_reprojection_error", "mm_per_px", "plane_rvec", "plane_tvec",
                 "fx", "fy", "cx", "cy"}
        try:
            return cls(np.asarray(data["camera_matrix"], float),
                       np.asarray(data["distortion_coefficients"], float),
                       int(data["image_width"]), int(data["image_height"]),
                       float(data.get("avg_reprojection_error", 0.0)),
                       data.get("mm_per_px"),
                       None if data.get("plane_rvec") is None else np.asarray(data["plane_rvec"]),
                       None if data.get("plane_tvec") is None else np.asarray(data["plane_tvec"]),
                       extra={k: v for k, v in data.items() if k not in known})
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a camera model dict: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the model as OpenCV FileStorage YAML (``.yaml``/``.yml``; ``.json`` also works).

        :raises OutputError: the file cannot be written.
        """
        import cv2

        path = Path(path)
        if not path.parent.exists():
            raise OutputError(f"cannot write {path}: folder {path.parent} does not exist")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        except cv2.error as exc:
            raise OutputError(f"cannot write camera model {path}: {exc}") from None
        if not fs.isOpened():
            raise OutputError(f"cannot write camera model {path}; check the folder is writable")
        fs.write("image_width", self.image_width)
        fs.write("image_height", self.image_height)
        fs.write("camera_matrix", self.camera_matrix)
        fs.write("distortion_coefficients", self.distortion.reshape(-1, 1))
        fs.write("avg_reprojection_error", float(self.avg_reprojection_error))
        if self.mm_per_px is not None:
            fs.write("mm_per_px", float(self.mm_per_px))
        if self.plane_rvec is not None and self.plane_tvec is not None:
            fs.write("plane_rvec", self.plane_rvec.reshape(3, 1))
            fs.write("plane_tvec", self.plane_tvec.reshape(3, 1))
        for key, value in self.extra.items():
            if isinstance(value, bool):
                fs.write(key, int(value))
            elif isinstance(value, (int, float, str)):
                fs.write(key, value)
        fs.release()
        return path

    @classmethod
    def load(cls, path: str | Path) -> CameraModel:
        """Read a model written by :meth:`save` (or by OpenCV's calibration sample).

        :raises InputError: the file is missing, not FileStorage, or lacks a required key.
        """
        import cv2

        path = Path(path)
        hint = "; write one with: feedvib calibrate --source IMAGES --out camera.yaml"
        if not path.is_file():
            raise InputError(f"camera model {path} does not exist{hint}")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
            ok = fs.isOpened()
        except (cv2.error, SystemError):
            # The parser raises cv2.error (wrapped in SystemError by the bindings) on text
            # that is not FileStorage.
            ok = False
        if not ok:
            raise InputError(f"camera model {path} is not OpenCV FileStorage YAML{hint}")
        try:
            k = fs.getNode("camera_matrix").mat()
            d = fs.getNode("distortion_coefficients").mat()
            if k is None or d is None or k.shape != (3, 3):
                raise InputError(f"camera model {path} lacks a 3×3 camera_matrix or "
                                 f"distortion_coefficients{hint}")
            width = fs.getNode("image_width")
            height = fs.getNode("image_height")
            if width.empty() or height.empty():
                raise InputError(f"camera model {path} lacks image_width/image_height{hint}")

            def real(name: str) -> float | None:
                node = fs.getNode(name)
                return None if node.empty() else float(node.real())

            def mat(name: str) -> np.ndarray | None:
                node = fs.getNode(name)
                return None if node.empty() else node.mat()

            extra: dict[str, Any] = {}
            root = fs.root()
            for key in root.keys():
                if key in {"camera_matrix", "distortion_coefficients", "image_width",
                           "image_height", "avg_reprojection_error", "mm_per_px",
                           "plane_rvec", "plane_tvec"}:
                    continue
                node = fs.getNode(key)
                if node.isString():
                    extra[key] = node.string()
                elif node.isInt():
                    extra[key] = int(node.real())
                elif node.isReal():
                    extra[key] = float(node.real())
            return cls(k, d, int(width.real()), int(height.real()),
                       real("avg_reprojection_error") or 0.0, real("mm_per_px"),
                       mat("plane_rvec"), mat("plane_tvec"), extra=extra)
        except cv2.error as exc:
            raise InputError(f"camera model {path} is malformed ({exc.err}){hint}") from None
        finally:
            fs.release()

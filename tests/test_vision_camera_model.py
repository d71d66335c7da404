"""CameraModel: FileStorage round trip (read back by plain cv2.FileStorage), geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from feedvib.errors import InputError
from feedvib.vision.camera_model import CameraModel


def test_default_is_the_virtual_rig_camera() -> None:
    m = CameraModel.default()
    assert (m.image_width, m.image_height) == (640, 480)
    assert m.has_plane
    # Fronto-parallel plane at z = 100 mm seen with f = 800 px: 0.125 mm per pixel.
    assert m.mm_per_px == pytest.approx(100.0 / m.fx)


def test_save_load_round_trip_and_plain_opencv_reads_it(tmp_path) -> None:
    m = CameraModel.default()
    path = m.save(tmp_path / "camera.yaml")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), m.camera_matrix)
    np.testing.assert_allclose(fs.getNode("distortion_coefficients").mat().ravel(),
                               m.distortion)
    assert int(fs.getNode("image_width").real()) == 640
    assert int(fs.getNode("image_height").real()) == 480
    assert fs.getNode("avg_reprojection_error").real() == 0.0
    fs.release()
    back = CameraModel.load(path)
    np.testing.assert_allclose(back.camera_matrix, m.camera_matrix)
    np.testing.assert_allclose(back.distortion, m.distortion)
    np.testing.assert_allclose(back.plane_tvec, m.plane_tvec)
    assert back.mm_per_px == pytest.approx(m.mm_per_px)
    assert back.extra["source"] == m.extra["source"]
    assert CameraModel.from_dict(m.to_dict()).fx == m.fx


def test_load_reads_a_file_written_by_opencv_alone(tmp_path) -> None:
    path = tmp_path / "other_tool.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.array([[500.0, 0, 320], [0, 505.0, 240], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.01, 0, 0, 0]]))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    m = CameraModel.load(path)
    assert (m.fx, m.fy, m.cx, m.cy) == (500.0, 505.0, 320.0, 240.0)
    assert not m.has_plane and m.mm_per_px is None


@pytest.mark.parametrize("text", ["not yaml at all: [", "%YAML:1.0\nimage_width: 640\n", ""])
def test_malformed_file_is_an_input_error(tmp_path, text: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match="feedvib calibrate"):
        CameraModel.load(path)


def test_missing_file_is_an_input_error(tmp_path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        CameraModel.load(tmp_path / "nope.yaml")


def test_ray_grid_matches_exact_undistortion() -> None:
    m = CameraModel.default()
    nx, ny = m.ray_grid()
    v, u = np.mgrid[0:480:37, 0:640:41]
    exact = m.undistort_points(np.column_stack([u.ravel(), v.ravel()]))
    assert np.abs(nx[v, u].ravel() - exact[:, 0]).max() * m.fx < 1e-3
    assert np.abs(ny[v, u].ravel() - exact[:, 1]).max() * m.fy < 1e-3


@settings(max_examples=30, deadline=None)
@given(st.floats(-40, 40), st.floats(-28, 28), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_plane_projection_inverts(x_mm: float, y_mm: float, rx: float, ry: float) -> None:
    base = CameraModel.default()
    m = base.with_plane(np.array([rx, ry, 0.1]), np.array([2.0, -3.0, 110.0]), 0.14)
    px = m.project_plane_points(np.array([[x_mm, y_mm]]))
    back = m.pixels_to_plane(px)
    np.testing.assert_allclose(back, [[x_mm, y_mm]], atol=1e-6)

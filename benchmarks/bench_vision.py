"""Deflection tracking speed and accuracy on rendered 640×480 frames, one core.

Compares, in the same run, feedvib's ROI tracker (default: edge fit; and with plain
``cornerSubPix`` corners) against the stock full-frame ``cv2.aruco.ArucoDetector.detectMarkers``
(and feedvib's own full-frame path). Rates are frames per CPU-second with one OpenCV thread,
which is the one-core figure even on a busy machine; wall-clock rates are reported alongside. Accuracy is
measured against the renderer's ground truth: the marker centres in pixels and the deflection
in micrometres, plus the sinusoid fit of the tracked trace.

Targets (issue 3): ROI tracking ≥ 1,000 frames/s, full-frame detection ≥ 100 frames/s,
sub-pixel error ≤ 0.05 px.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from feedvib.config import SensorParams
from feedvib.vision.check import fit_sinusoid, noise_floor_um
from feedvib.vision.track import DeflectionTracker
from feedvib.vision.virtual_camera import VirtualCamera, render_sequence

N_FRAMES = 480
"""Distinct frames (4 s at 120 fps); the sinusoid is periodic over them so they loop cleanly."""
PASSES = 3
AMP_MM = 1.5
FREQ_HZ = 12.0


def _timed(func, frames, passes: int) -> tuple[float, float]:
    """(frames per CPU-second of this process, frames per wall-clock second).

    With one OpenCV thread the process's CPU time is the time on one core, whatever else the
    machine runs at the same moment; the wall-clock rate is reported alongside.
    """
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for _ in range(passes):
        for f in frames:
            func(f)
    n = passes * len(frames)
    return n / (time.process_time() - cpu0), n / (time.perf_counter() - wall0)


def _accuracy(camera: VirtualCamera, frames: list, edges: bool) -> dict:
    """Errors of marker centres (px) and deflection (µm) against the renderer's truth."""
    tracker = DeflectionTracker(camera.model, camera.layout,
                                zero_mm=camera.layout.rest_offset_mm, edges=edges)
    centre_err, defl_err, ts, ys = [], [], [], []
    for f in frames:
        s = tracker.update(f.image, f.exposure_time_s)
        truth = camera.marker_corners_px(f.carriage_mm, f.deflection_mm)
        centre_err.append(np.hypot(*(np.array(s.tip_px) - truth[1].mean(axis=0))))
        centre_err.append(np.hypot(*(np.array(s.reference_px) - truth[0].mean(axis=0))))
        defl_err.append(s.deflection_mm - f.deflection_mm)
        ts.append(s.timestamp_s)
        ys.append(s.deflection_mm)
    err = np.array(centre_err)
    return {"centre_error_rms_px": float(np.sqrt(np.mean(err ** 2))),
            "centre_error_max_px": float(err.max()),
            "deflection_error_rms_um": float(np.sqrt(np.mean(np.square(defl_err))) * 1000),
            "fit": fit_sinusoid(np.array(ts), np.array(ys))}


def _pixel_locking(camera_noisy: VirtualCamera) -> dict:
    """Peak-to-peak deflection error (px) over sub-pixel steps on noise-free frames."""
    cam = VirtualCamera(camera_noisy.model, camera_noisy.layout, noise_gray=0.0)
    steps = np.arange(33) * cam.model.mm_per_px / 32
    out = {}
    for name, edges in (("edge_fit", True), ("cornersubpix_only", False)):
        tracker = DeflectionTracker(cam.model, cam.layout,
                                    zero_mm=cam.layout.rest_offset_mm, edges=edges)
        err = [tracker.update(cam.render(0, d), k / 120).deflection_mm - d
               for k, d in enumerate(steps)]
        out[name] = float(np.ptp(err) / cam.model.mm_per_px)
    return out


def run() -> dict:
    cv2.setNumThreads(1)
    camera = VirtualCamera()
    fps = 120.0
    t = np.arange(N_FRAMES + 1) / fps
    deflection = AMP_MM * np.sin(2 * np.pi * FREQ_HZ * t)
    frames = list(render_sequence(camera, t, np.zeros_like(t), deflection,
                                  SensorParams(camera_fps=fps, camera_drop_prob=0.0),
                                  np.random.default_rng(0)))[:N_FRAMES]
    images = [f.image for f in frames]
    zero = camera.layout.rest_offset_mm

    # --- speed ------------------------------------------------------------------------------
    roi = DeflectionTracker(camera.model, camera.layout, zero_mm=zero)
    clock = iter(range(10**9))
    roi_fps, roi_wall = _timed(lambda im: roi.update(im, next(clock) / fps), images, PASSES)
    plain = DeflectionTracker(camera.model, camera.layout, zero_mm=zero, edges=False)
    clock2 = iter(range(10**9))
    plain_fps, plain_wall = _timed(lambda im: plain.update(im, next(clock2) / fps), images,
                                   PASSES)
    full = DeflectionTracker(camera.model, camera.layout, zero_mm=zero, roi=False)
    full_fps, full_wall = _timed(lambda im: full.update(im, 0.0), images, 1)
    stock = cv2.aruco.ArucoDetector(camera.layout.aruco_dictionary(),
                                    cv2.aruco.DetectorParameters())
    stock_fps, stock_wall = _timed(lambda im: stock.detectMarkers(im), images, 1)

    # --- accuracy against the ground truth --------------------------------------------------
    accuracy = {name: _accuracy(camera, frames, edges) for name, edges in
                (("edge_fit", True), ("cornersubpix_only", False))}
    fit = accuracy["edge_fit"].pop("fit")
    accuracy["cornersubpix_only"].pop("fit")

    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    stock_sub = cv2.aruco.ArucoDetector(camera.layout.aruco_dictionary(), params)
    stock_err = []
    for f in frames[:120]:
        corners, ids, _ = stock_sub.detectMarkers(f.image)
        truth = camera.marker_corners_px(f.carriage_mm, f.deflection_mm)
        for c, i in zip(corners, np.asarray(ids).ravel(), strict=True):
            stock_err.append(np.hypot(*(np.asarray(c).reshape(4, 2).mean(0)
                                        - truth[int(i)].mean(0))))

    rest = [f.image for f in render_sequence(camera, np.array([0.0, 1.0]), np.zeros(2),
                                             np.zeros(2), SensorParams(camera_drop_prob=0.0),
                                             np.random.default_rng(1))]
    still = DeflectionTracker(camera.model, camera.layout, zero_mm=zero)
    floor = noise_floor_um(np.array([still.update(im, k / fps).deflection_mm
                                     for k, im in enumerate(rest)]))

    result = {
        "frames": N_FRAMES, "image": "640x480", "threads": cv2.getNumThreads(),
        "roi_tracker_fps": round(roi_fps, 1),
        "roi_tracker_cornersubpix_only_fps": round(plain_fps, 1),
        "full_frame_tracker_fps": round(full_fps, 1),
        "stock_detectMarkers_fps": round(stock_fps, 1),
        "ratio_roi_vs_stock_full_frame": round(roi_fps / stock_fps, 2),
        "ratio_roi_cornersubpix_only_vs_stock_full_frame": round(plain_fps / stock_fps, 2),
        "wall_clock_fps": {"roi_tracker": round(roi_wall, 1),
                           "roi_tracker_cornersubpix_only": round(plain_wall, 1),
                           "full_frame_tracker":
                           round(full_wall, 1), "stock_detectMarkers": round(stock_wall, 1)},
        "fps_basis": "frames per CPU-second of this process, one OpenCV thread",
        "roi_full_detections": roi.full_detections,
        "centre_error_rms_px": accuracy["edge_fit"]["centre_error_rms_px"],
        "centre_error_max_px": accuracy["edge_fit"]["centre_error_max_px"],
        "deflection_error_rms_um": accuracy["edge_fit"]["deflection_error_rms_um"],
        "cornersubpix_only": accuracy["cornersubpix_only"],
        "stock_subpix_centre_error_rms_px": float(np.sqrt(np.mean(np.square(stock_err)))),
        "pixel_locking_px": _pixel_locking(camera),
        "amplitude_error_pct": 100 * (fit.amplitude_mm / AMP_MM - 1),
        "frequency_error_pct": 100 * (fit.freq_hz / FREQ_HZ - 1),
        "noise_floor_um": floor,
        "targets": {"roi_tracker_fps": ">= 1000", "full_frame_fps": ">= 100",
                    "centre_error_rms_px": "<= 0.05"},
    }
    result["passed"] = bool(roi_fps >= 1000 and full_fps >= 100
                            and result["centre_error_rms_px"] <= 0.05)
    return result


if __name__ == "__main__":
    from benchmarks.run import module_main

    module_main("vision")

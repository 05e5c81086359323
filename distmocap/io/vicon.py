"""Vicon calibration files (``.xcp``, XML), read into and written from a `Rig`.

A ``.xcp`` file holds one ``<Camera>`` element per camera, with its sensor in attributes and its
calibration in ``<KeyFrames><KeyFrame .../></KeyFrames>``::

    <Cameras VERSION="1.0">
      <Camera DEVICEID="2107123" SENSOR_SIZE="2048 1088" PIXEL_ASPECT_RATIO="1" ...>
        <KeyFrames>
          <KeyFrame FRAME="0" FOCAL_LENGTH="1723.4" PRINCIPAL_POINT="1021.2 547.9"
                    POSITION="-3012.5 2480.1 2210.7" ORIENTATION="0.61 -0.22 0.31 0.69"
                    VICON_RADIAL2="ThreeParameter 1020.8 548.3 -2.1e-08 1.3e-15 0"
                    IMAGE_ERROR="0.14" WORLD_ERROR="0.31"/>
        </KeyFrames>
      </Camera>
    </Cameras>

Conventions (those of the published converters, e.g. Pose2Sim's ``calib_vicon_fun``):

- ``POSITION`` is the camera centre in the world, millimetres; ``t = -R @ POSITION / 1000``.
- ``ORIENTATION`` is a unit quaternion ``x y z w`` (scalar last) whose rotation matrix is the
  world -> camera rotation ``R`` (the camera looks along its +z axis, v down, as distmocap's).
- ``FOCAL_LENGTH`` is ``fx`` in pixels and ``fy = fx / PIXEL_ASPECT_RATIO``; ``SKEW`` (absent
  in most files) is ``K[0, 1]``.
- ``VICON_RADIAL2 = "<model name> cx cy w1 w2 w3"`` is Vicon's radial model around the centre
  ``(cx, cy)``, in pixels, from distorted to ideal pixels (`geometry.lens.vicon_undistort`);
  the older ``VICON_RADIAL = "w1 w2"`` is the same model around the principal point. It is
  converted to OpenCV's coefficients by a fit over the image (`geometry.lens.vicon_to_opencv`):
  exact when the model is off, within ~1e-3 px for a centre on the principal point, and within
  a few hundredths of a pixel for a centre a few pixels away (tangential terms absorb it to
  first order). A camera converted worse than ``MAX_CONVERSION_ERROR_PX`` gets a warning.
- ``IMAGE_ERROR`` (pixels) is kept as the camera's image error (`Rig.image_error`).
- A camera is named by its ``DEVICEID`` (its serial number; ``USERID`` when there is none).
"""

from __future__ import annotations

import logging
import numpy as np
from scipy.spatial.transform import Rotation

from distmocap.errors import FormatError
from distmocap.geometry.camera import Rig
from distmocap.geometry.lens import opencv_to_vicon, vicon_to_opencv
from distmocap.io._tables import _name_problem, _read_bytes
from distmocap.io._xml import XmlFile, attrs_text, number_text, numbers_text, write_text

__all__ = ["read_xcp", "write_xcp", "MAX_CONVERSION_ERROR_PX"]

logger = logging.getLogger(__name__)

MAX_CONVERSION_ERROR_PX = 0.05
"""A lens model converted less faithfully than this (pixels, worst point of the image) is
reported in a warning."""
QUATERNION_TOLERANCE = 1e-3
"""Largest departure of ``ORIENTATION``'s norm from 1 that is taken for rounding."""


def read_xcp(path) -> Rig:
    """Read a Vicon ``.xcp`` calibration (see the module docstring for the conventions).

    Cameras keep the order of their ``<Camera>`` elements. A camera without a ``KeyFrame`` (not
    calibrated) is left out with a warning; a camera with several (a moving camera) uses the
    first, with a warning.

    Raises
    ------
    FormatError
        One line naming the file, the line of the element and the camera: XML syntax error,
        root not ``<Cameras>``, no camera, a missing or malformed attribute (not numbers, wrong
        count, not finite), a focal length, aspect ratio or sensor size not positive, a
        quaternion that is not of unit norm, duplicate camera names.
    """
    xml = XmlFile(path, _read_bytes(path))
    root = xml.root
    if root.tag != "Cameras":
        xml.fail(root, "is not a Vicon calibration: the root element must be <Cameras>")
    cameras = []
    for element in root.find_all("Camera"):
        name = element.attrib.get("DEVICEID") or element.attrib.get("USERID")
        if name is None:
            xml.fail(element, "has neither a DEVICEID nor a USERID attribute")
        problem = _name_problem(name)
        if problem:
            xml.fail(element, f"camera name (DEVICEID) {problem}", camera=name)
        frames = [k for kf in element.find_all("KeyFrames") for k in kf.find_all("KeyFrame")]
        if not frames:
            logger.warning("%s, line %d: camera %r has no KeyFrame (not calibrated); left out",
                           path, element.line, name)
            continue
        if len(frames) > 1:
            logger.warning("%s, line %d: camera %r has %d KeyFrames; the first one is used",
                           path, element.line, name, len(frames))
        cameras.append(_camera(xml, element, frames[0], name))
    if not cameras:
        xml.fail(root, "holds no calibrated <Camera>")
    names = [c["name"] for c in cameras]
    seen = {}
    for c in cameras:
        if c["name"] in seen:
            raise FormatError(path, f"duplicate camera name (lines {seen[c['name']]} and "
                                    f"{c['line']})", line=c["line"], camera=c["name"])
        seen[c["name"]] = c["line"]
    return Rig(tuple(names), np.array([c["size"] for c in cameras]),
               np.array([c["K"] for c in cameras]), np.array([c["dist"] for c in cameras]),
               np.array([c["R"] for c in cameras]), np.array([c["t"] for c in cameras]),
               image_error=np.array([c["image_error"] for c in cameras]))


def _camera(xml: XmlFile, element, frame, name) -> dict:
    size = xml.numbers(element, "SENSOR_SIZE", 2, name)
    if not all(v > 0 and v == int(v) for v in size):
        xml.fail(element, f"SENSOR_SIZE must be two positive integers, got {size}", name)
    aspect = xml.number(element, "PIXEL_ASPECT_RATIO", name, default=1.0)
    if aspect <= 0:
        xml.fail(element, f"PIXEL_ASPECT_RATIO must be > 0, got {aspect!r}", name)
    skew = xml.number(element, "SKEW", name, default=0.0)
    f = xml.number(frame, "FOCAL_LENGTH", name)
    if f <= 0:
        xml.fail(frame, f"FOCAL_LENGTH must be > 0 (pixels), got {f!r}", name)
    pp = xml.numbers(frame, "PRINCIPAL_POINT", 2, name)
    position = np.array(xml.numbers(frame, "POSITION", 3, name)) / 1000.0
    q = np.array(xml.numbers(frame, "ORIENTATION", 4, name))
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        xml.fail(frame, f"ORIENTATION must be a unit quaternion (x y z w), its norm is {norm:.6g}",
                 name)
    R = Rotation.from_quat(q).as_matrix()  # scipy: scalar last, as Vicon writes it
    K = np.array([[f, skew, pp[0]], [0.0, f / aspect, pp[1]], [0.0, 0.0, 1.0]])
    if "VICON_RADIAL2" in frame.attrib:
        values = xml.numbers(frame, "VICON_RADIAL2", None, name, skip_words=True)
        if len(values) not in (4, 5):
            xml.fail(frame, "VICON_RADIAL2 must be a model name and cx cy w1 w2 [w3], got "
                            f"{frame.attrib['VICON_RADIAL2']!r}", name)
        center, w = values[:2], (values[2:] + [0.0])[:3]
    elif "VICON_RADIAL" in frame.attrib:
        values = xml.numbers(frame, "VICON_RADIAL", None, name, skip_words=True)
        if len(values) not in (2, 3):
            xml.fail(frame, "VICON_RADIAL must be w1 w2 [w3], got "
                            f"{frame.attrib['VICON_RADIAL']!r}", name)
        center, w = pp, (values + [0.0])[:3]
    else:
        center, w = pp, [0.0, 0.0, 0.0]
    dist, error = vicon_to_opencv(K, size, center, w, aspect)
    if not error <= MAX_CONVERSION_ERROR_PX:
        logger.warning("%s, line %d: camera %r: Vicon's radial model becomes OpenCV's within "
                       "%.3g px only (worst point of the image)", xml.path, frame.line, name,
                       error)
    image_error = np.nan
    if "IMAGE_ERROR" in frame.attrib:
        image_error = xml.number(frame, "IMAGE_ERROR", name)
        if image_error < 0:
            xml.fail(frame, f"IMAGE_ERROR must be >= 0 (pixels), got {image_error!r}", name)
        if image_error == 0:
            image_error = np.nan  # not measured
    return {"name": name, "line": element.line, "size": [int(v) for v in size], "K": K,
            "dist": dist, "R": R, "t": -R @ position, "image_error": image_error}


def write_xcp(path, rig: Rig) -> np.ndarray:
    """Write `rig` as a Vicon ``.xcp`` calibration (atomically).

    OpenCV distortion is converted to Vicon's radial model around the principal point
    (`geometry.lens.opencv_to_vicon`); tangential terms have no counterpart there.

    Returns
    -------
    max_error_px : (C,) ndarray, worst disagreement over each image between the rig's lens
        model and the one written (0 where the rig has no distortion)
    """
    lines = ['<?xml version="1.0" encoding="UTF-8" standalone="no" ?>',
             '<Cameras VERSION="1.0">']
    errors = np.zeros(len(rig))
    for i, name in enumerate(rig.names):
        K = rig.K[i]
        center, w, aspect, errors[i] = opencv_to_vicon(K, rig.dist[i], rig.size[i])
        q = Rotation.from_matrix(rig.R[i]).as_quat()
        position = rig.centers[i] * 1000.0
        attrs = {"FRAME": "0", "FOCAL_LENGTH": number_text(K[0, 0]),
                 "PRINCIPAL_POINT": numbers_text(K[:2, 2]), "POSITION": numbers_text(position),
                 "ORIENTATION": numbers_text(q),
                 "VICON_RADIAL2": "ThreeParameter " + numbers_text(np.concatenate([center, w]))}
        if np.isfinite(rig.image_error[i]):
            attrs["IMAGE_ERROR"] = number_text(rig.image_error[i])
        camera = {"DEVICEID": name, "USERID": str(i + 1), "TYPE": "distmocap",
                  "SENSOR_SIZE": numbers_text(rig.size[i]), "PIXEL_ASPECT_RATIO": number_text(aspect)}
        if K[0, 1] != 0:
            camera["SKEW"] = number_text(K[0, 1])
        lines.append(f"  <Camera {attrs_text(camera)}>")
        lines.append("    <KeyFrames>")
        lines.append(f"      <KeyFrame {attrs_text(attrs)}/>")
        lines.append("    </KeyFrames>")
        lines.append("  </Camera>")
    lines.append("</Cameras>")
    write_text(path, "\n".join(lines) + "\n")
    return errors


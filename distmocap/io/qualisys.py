"""Qualisys calibration files (``.qca.txt``, XML as QTM exports it), read into and written from a
`Rig`.

::

    <calibration source="..." created="..." type="regular">
      <cameras>
        <camera active="1" serial="21324" model="Miqus M3" avg-residual="0.21" ...>
          <fov_marker left="0" top="0" right="1823" bottom="1087"/>
          <transform x="-3012.5" y="2480.1" z="2210.7" r11="..." ... r33="..."/>
          <intrinsic focalLengthU="110298.2" focalLengthV="110301.7" centerPointU="58301.1"
                     centerPointV="34870.2" skew="0" sensorMinU="0" sensorMaxU="116735" ...
                     radialDistortion1="-0.051" radialDistortion2="0.083" radialDistortion3="0"
                     tangentalDistortion1="0.0002" tangentalDistortion2="-0.0001"/>
        </camera>
      </cameras>
    </calibration>

Conventions (those of the published converters, e.g. Pose2Sim's ``calib_qca_fun``):

- ``transform``: ``x y z`` is the camera centre in the world, millimetres; ``r11 .. r33`` (row
  ``i``, column ``j``) is the world -> camera rotation ``M`` of a camera frame that looks along
  its -z axis with v up, so distmocap's ``R = diag(1, -1, -1) @ M`` and ``t = -R @ centre``.
  ``M`` is rounded in the file: it is taken to the nearest rotation (and rejected when further
  than ``ROTATION_TOLERANCE`` from one).
- ``intrinsic``: focal lengths, principal point and skew are in sub-pixels of the sensor (QTM
  writes 64 per pixel for marker cameras) or in pixels (some video cameras); the unit is the one
  that puts ``sensorMaxU`` (else ``2 x centerPointU``) within 8 times the image width. The
  principal point is taken relative to the top-left corner of the field of view.
- The image is the marker field of view ``fov_marker`` (``fov_video`` when there is none):
  ``width = right - left + 1``; centroids are pixels of that field of view.
- Distortion: ``radialDistortion1..3`` and ``tangentalDistortion1..2`` are OpenCV's
  ``k1 k2 k3`` and ``p1 p2`` on normalized coordinates, used as they are (Pose2Sim divides them
  by 64 too; a dimensionless coefficient has no sub-pixel unit).
- A camera is named by its ``serial``; one with ``active="0"`` is left out with a warning.
- ``avg-residual`` is a 3D residual in millimetres, not an image error: it is not read.
"""

from __future__ import annotations

import logging
from xml.sax.saxutils import quoteattr

import numpy as np

from distmocap.errors import FormatError
from distmocap.geometry.camera import Rig
from distmocap.io._tables import _name_problem, _read_bytes
from distmocap.io._xml import XmlFile, number_text, write_text

__all__ = ["read_qca", "write_qca"]

logger = logging.getLogger(__name__)

ROTATION_TOLERANCE = 1e-3
"""Largest ``|M M^T - I|`` (any element) taken for the rounding of a rotation matrix."""
SUBPIXELS = 64
"""Sub-pixels per pixel of QTM's marker cameras (the unit `write_qca` uses)."""
_FLIP = np.diag([1.0, -1.0, -1.0])
_R_KEYS = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


def read_qca(path) -> Rig:
    """Read a Qualisys ``.qca.txt`` calibration (see the module docstring for the conventions).

    Raises
    ------
    FormatError
        One line naming the file, the line of the element and the camera: XML syntax error,
        root not ``<calibration>``, no ``<cameras>`` or no active camera, a missing element or
        attribute, a malformed value (not a number, not finite), an empty field of view, a focal
        length not positive, a rotation matrix that is not one, duplicate serials.
    """
    xml = XmlFile(path, _read_bytes(path))
    root = xml.root
    if root.tag != "calibration":
        xml.fail(root, "is not a Qualisys calibration: the root element must be <calibration>")
    group = root.find("cameras")
    if group is None:
        xml.fail(root, "has no <cameras> element")
    cameras = []
    for element in group.find_all("camera"):
        name = element.attrib.get("serial")
        if name is None:
            xml.fail(element, "has no serial attribute")
        problem = _name_problem(name)
        if problem:
            xml.fail(element, f"camera name (serial) {problem}", camera=name)
        if element.attrib.get("active", "1").strip() == "0":
            logger.warning("%s, line %d: camera %r is not active; left out", path,
                           element.line, name)
            continue
        cameras.append(_camera(xml, element, name))
    if not cameras:
        xml.fail(group, "holds no active <camera>")
    seen = {}
    for c in cameras:
        if c["name"] in seen:
            raise FormatError(path, f"duplicate camera serial (lines {seen[c['name']]} and "
                                    f"{c['line']})", line=c["line"], camera=c["name"])
        seen[c["name"]] = c["line"]
    return Rig(tuple(c["name"] for c in cameras), np.array([c["size"] for c in cameras]),
               np.array([c["K"] for c in cameras]), np.array([c["dist"] for c in cameras]),
               np.array([c["R"] for c in cameras]), np.array([c["t"] for c in cameras]))


def _child(xml: XmlFile, element, tags, name):
    for tag in tags:
        found = element.find(tag)
        if found is not None:
            return found
    xml.fail(element, f"has no <{tags[0]}> element", name)


def _camera(xml: XmlFile, element, name) -> dict:
    fov = _child(xml, element, ("fov_marker", "fov_video"), name)
    left, top, right, bottom = (xml.number(fov, k, name) for k in ("left", "top", "right",
                                                                    "bottom"))
    width, height = right - left + 1, bottom - top + 1
    if not (width >= 1 and height >= 1 and width == int(width) and height == int(height)):
        xml.fail(fov, f"must span whole pixels, got left={left:g} top={top:g} right={right:g} "
                      f"bottom={bottom:g}", name)
    intr = _child(xml, element, ("intrinsic",), name)
    fu, fv = xml.number(intr, "focalLengthU", name), xml.number(intr, "focalLengthV", name)
    cu, cv = xml.number(intr, "centerPointU", name), xml.number(intr, "centerPointV", name)
    skew = xml.number(intr, "skew", name, default=0.0)
    if not (fu > 0 and fv > 0):
        xml.fail(intr, f"focalLengthU, focalLengthV must be > 0, got {fu!r}, {fv!r}", name)
    reference = (xml.number(intr, "sensorMaxU", name) if "sensorMaxU" in intr.attrib
                 else 2.0 * cu)
    unit = SUBPIXELS if reference > 8 * (right + 1) else 1
    K = np.array([[fu / unit, skew / unit, cu / unit - left],
                  [0.0, fv / unit, cv / unit - top], [0.0, 0.0, 1.0]])
    k1, k2, k3 = (xml.number(intr, f"radialDistortion{i}", name, default=0.0) for i in (1, 2, 3))
    p1, p2 = (xml.number(intr, f"tangentalDistortion{i}", name, default=0.0) for i in (1, 2))
    transform = _child(xml, element, ("transform",), name)
    centre = np.array([xml.number(transform, k, name) for k in "xyz"]) / 1000.0
    M = np.array([xml.number(transform, k, name) for k in _R_KEYS]).reshape(3, 3)
    off = float(np.max(np.abs(M @ M.T - np.eye(3))))
    if not (off <= ROTATION_TOLERANCE and np.linalg.det(M) > 0):
        xml.fail(transform, "r11 .. r33 must be a rotation matrix (orthonormal, det +1), "
                            f"max |M M^T - I| = {off:.3g}, det = {np.linalg.det(M):.6g}", name)
    u, _, vt = np.linalg.svd(M)
    R = _FLIP @ (u @ vt)
    return {"name": name, "line": element.line, "size": [int(width), int(height)], "K": K,
            "dist": np.array([k1, k2, p1, p2, k3]), "R": R, "t": -R @ centre}


def write_qca(path, rig: Rig) -> None:
    """Write `rig` as a Qualisys ``.qca.txt`` calibration (atomically; intrinsics in 1/64 px).

    OpenCV's model is Qualisys's: the lens is written exactly.
    """
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<calibration source="distmocap" type="regular">', "  <cameras>"]
    for i, name in enumerate(rig.names):
        w, h = (int(v) for v in rig.size[i])
        K = rig.K[i] * SUBPIXELS
        M = _FLIP @ rig.R[i]
        centre = rig.centers[i] * 1000.0
        k1, k2, p1, p2, k3 = rig.dist[i]
        lines.append(f"    <camera active=\"1\" serial={quoteattr(name)} model=\"distmocap\">")
        lines.append(f'      <fov_marker left="0" top="0" right="{w - 1}" bottom="{h - 1}"/>')
        transform = " ".join(f'{k}="{number_text(v)}"' for k, v in zip("xyz", centre))
        transform += " " + " ".join(f'{k}="{number_text(v)}"' for k, v in zip(_R_KEYS, M.ravel()))
        lines.append(f"      <transform {transform}/>")
        intrinsic = {"sensorMinU": 0, "sensorMaxU": w * SUBPIXELS - 1, "sensorMinV": 0,
                     "sensorMaxV": h * SUBPIXELS - 1, "focalLengthU": K[0, 0],
                     "focalLengthV": K[1, 1], "centerPointU": K[0, 2], "centerPointV": K[1, 2],
                     "skew": K[0, 1], "radialDistortion1": k1, "radialDistortion2": k2,
                     "radialDistortion3": k3, "tangentalDistortion1": p1,
                     "tangentalDistortion2": p2}
        lines.append("      <intrinsic " + " ".join(f'{k}="{number_text(v)}"'
                                                   for k, v in intrinsic.items()) + "/>")
        lines.append("    </camera>")
    lines += ["  </cameras>", "</calibration>"]
    write_text(path, "\n".join(lines) + "\n")

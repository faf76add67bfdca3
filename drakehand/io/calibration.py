"""Read and write camera calibrations: the anipose TOML and its Pose2Sim flavour; read the plain
text of OpenCV stereo-calibration scripts (:func:`read_text_calibration`).

anipose: ``[cam_0] … [cam_N]`` tables with ``name``, ``size = [w, h]``, ``matrix`` (3x3),
``distortions`` (5 values), ``rotation`` (Rodrigues vector, world->camera) and ``translation``
(world->camera, in the calibration board's unit, often millimetres), plus ``[metadata]``.
Pose2Sim: the same fields in tables named after the cameras, 4 distortion coefficients,
translations in metres and ``fisheye = false``. ``rotation`` may also be a 3x3 matrix. Entries that
are no camera field (e.g. a ``CreationDate`` a recording tool adds) are ignored with one warning
that lists them.

The length unit is never guessed: callers state it (``unit="m"`` or ``"mm"``), and a rig whose size
is implausible for that unit (camera centres a median of under 5 cm or over 50 m apart) is an error
unless ``force_unit=True``. Every value must be finite, focal lengths positive and of a plausible
size for the image, the principal point near the image.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
import tomli_w

from drakehand.base.atomic_files import atomic_write_text
from drakehand.base.natural_order import natural_key
from drakehand.base.options import check_choice
from drakehand.base.strict_toml import TableReader, load_toml
from drakehand.camera import Camera, CameraRig

Unit = Literal["m", "mm"]
UNITS = {"m": 1.0, "mm": 1e-3}  # metres per unit
Flavour = Literal["anipose", "pose2sim"]
_CAMERA_FIELDS = ("name", "size", "matrix", "distortions", "rotation", "translation", "fisheye",
                  "time_offset_frames")
# Plausible distance between camera centres for a motion-capture rig, in metres.
_PLAUSIBLE_SPREAD_M = (0.05, 50.0)


class CalibrationUnitWarning(UserWarning):
    """The rig's size looks implausible for the declared length unit (with ``force_unit``)."""


def read_calibration(path: str | Path, *, unit: Unit, camera_order: Sequence[str] | None = None,
                     force_unit: bool = False) -> CameraRig:
    """Read an anipose / Pose2Sim calibration TOML.

    Args:
        path: the TOML file.
        unit: length unit of ``translation`` in the file: "m" or "mm" (converted to metres).
        camera_order: camera names in the order wanted; default natural order of the table names.
        force_unit: accept a rig whose size is implausible for ``unit`` (with a warning).

    Raises:
        ValueError: naming the file, table and field that is missing or malformed, or the unit
            when the distances between camera centres are implausible for it (e.g. a rig of 3000
            "metres", or of 3 mm) and ``force_unit`` is not set.

    Warns:
        CalibrationUnitWarning: with ``force_unit``, where the rig's size is implausible.
    """
    path = Path(path)
    check_choice("unit", unit, Unit)
    data = load_toml(path)
    root = TableReader(data, str(path))
    sections = [k for k, v in data.items() if isinstance(v, dict) and (
        "matrix" in v or set(v) & set(_CAMERA_FIELDS) - {"name", "fisheye"})]
    if not sections:
        raise ValueError(f"{path}: no camera tables (tables with a 'matrix' field) found")
    ignored = [key for key in data if key not in sections and key != "metadata"]
    for key in ignored:  # e.g. CreationDate written by a recording tool: read, unused, reported
        root.raw(key)
    root.raw("metadata", default={})
    cameras = []
    for key in sections:
        camera, extras = _read_camera(root.table(key), key, UNITS[unit])
        cameras.append(camera)
        ignored += [f"[{key}].{e}" for e in extras]
    if ignored:
        warnings.warn(f"{path}: ignoring entries that are not camera fields: {', '.join(ignored)}",
                      stacklevel=2)
    by_name = {c.name: c for c in cameras}
    if len(by_name) != len(cameras):
        raise ValueError(f"{path}: duplicate camera names {[c.name for c in cameras]}")
    if camera_order is None:
        order = sorted(by_name, key=natural_key)
    else:
        missing = [n for n in camera_order if n not in by_name]
        if missing:
            raise ValueError(f"camera_order: {missing} not in {path} (has {sorted(by_name)})")
        order = list(camera_order)
    rig = CameraRig(tuple(by_name[n] for n in order))
    _check_unit_plausible(rig, unit, path, force_unit)
    return rig


def _read_camera(t: TableReader, key: str, to_metres: float) -> tuple[Camera, list[str]]:
    """A camera table, and the names of the fields it holds beyond the camera fields."""
    name = t.str("name", default=key)
    size = t.raw("size")
    if not (isinstance(size, list) and len(size) == 2 and all(_is_number(v) for v in size)):
        raise ValueError(f"{t.where}.size: expected [width, height], got {size!r}")
    K = _matrix(t, "matrix", (3, 3))
    distortion = np.asarray(t.raw("distortions"), dtype=object)
    if distortion.ndim != 1 or not all(_is_number(v) for v in distortion):
        raise ValueError(f"{t.where}.distortions: expected 4 or 5 numbers, got {t.raw('distortions')!r}")
    distortion = distortion.astype(float)
    if distortion.size > 5:
        if np.any(distortion[5:] != 0):
            raise ValueError(f"{t.where}.distortions: {distortion.size} coefficients with non-zero "
                             "rational/thin-prism terms are not supported (expected k1, k2, p1, p2[, k3])")
        distortion = distortion[:5]
    if distortion.size not in (4, 5):
        raise ValueError(f"{t.where}.distortions: expected 4 or 5 numbers, got {distortion.size}")
    rotation = np.asarray(t.raw("rotation"), dtype=object)
    if rotation.shape == (3,) and all(_is_number(v) for v in rotation):
        R, _ = cv2.Rodrigues(rotation.astype(float))
    elif rotation.shape == (3, 3) and all(_is_number(v) for v in rotation.ravel()):
        R = rotation.astype(float)
        if not _is_rotation(R):
            raise ValueError(f"{t.where}.rotation: the 3x3 matrix is not a rotation")
    else:
        raise ValueError(f"{t.where}.rotation: expected a Rodrigues vector (3 numbers) or a 3x3 "
                         f"matrix, got {t.raw('rotation')!r}")
    translation = t.vector("translation", 3)
    for field_name, value in (("matrix", K), ("distortions", distortion), ("rotation", R),
                              ("translation", np.asarray(translation))):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{t.where}.{field_name}: expected finite numbers, got {np.asarray(value).tolist()}")
    width, height = (float(v) for v in size)
    if not (np.isfinite(width) and np.isfinite(height) and width >= 1 and height >= 1
            and width == round(width) and height == round(height)):
        raise ValueError(f"{t.where}.size: expected [width, height] in whole pixels >= 1, got {size!r}")
    _check_intrinsics(K, width, height, f"{t.where}.matrix")
    if t.bool("fisheye", default=False):
        raise ValueError(f"{t.where}.fisheye: fisheye cameras are not supported")
    offset = t.raw("time_offset_frames", default=0.0)  # (read by read_time_offsets)
    if not (_is_number(offset) and np.isfinite(float(offset))):
        raise ValueError(f"{t.where}.time_offset_frames: expected a number of frames, got {offset!r}")
    extras = sorted(set(t.keys()) - set(_CAMERA_FIELDS))
    for extra in extras:
        t.raw(extra)  # tolerated extras are read but unused (reported by the caller)
    t.finish()
    try:
        camera = Camera(name=name, K=K, distortion=distortion, R_CW=R,
                        p_CW=np.asarray(translation) * to_metres,
                        image_size=(int(round(size[0])), int(round(size[1]))))
    except ValueError as error:
        raise ValueError(f"{t.where}: {error}") from None
    return camera, extras


def _check_intrinsics(K: np.ndarray, width: float, height: float, where: str) -> None:
    """Focal lengths of a plausible size for the image, the principal point near it."""
    diagonal = float(np.hypot(width, height))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (0.05 * diagonal <= fx <= 50 * diagonal and 0.05 * diagonal <= fy <= 50 * diagonal):
        raise ValueError(f"{where}: focal lengths fx = {fx:.6g}, fy = {fy:.6g} px are implausible "
                         f"for a {width:g}x{height:g} image (expected {0.05 * diagonal:.0f}-{50 * diagonal:.0f} px)")
    if not (-0.5 * width <= cx <= 1.5 * width and -0.5 * height <= cy <= 1.5 * height):
        raise ValueError(f"{where}: principal point ({cx:.6g}, {cy:.6g}) px lies far outside the "
                         f"{width:g}x{height:g} image")


def _is_rotation(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0)


def _matrix(t: TableReader, key: str, shape) -> np.ndarray:
    value = t.raw(key)
    array = np.asarray(value, dtype=object)
    if array.shape != shape or not all(_is_number(v) for v in array.ravel()):
        raise ValueError(f"{t.where}.{key}: expected a {shape[0]}x{shape[1]} array of numbers, got {value!r}")
    return array.astype(float)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def rig_spread_m(rig: CameraRig) -> float:
    """Median distance between camera centres (m); 0 for a single camera."""
    centers = rig.centers_W
    if len(centers) < 2:
        return 0.0
    i, j = np.triu_indices(len(centers), 1)
    return float(np.median(np.linalg.norm(centers[i] - centers[j], axis=1)))


def _check_unit_plausible(rig: CameraRig, unit: str, path, force: bool, question: str | None = None) -> None:
    spread = rig_spread_m(rig)
    if len(rig) < 2:
        return
    centers = rig.centers_W
    for i, first in enumerate(rig):  # no unit makes two cameras one: a block copied, not a unit
        for j in range(i + 1, len(rig)):
            second = rig.cameras[j]
            if np.linalg.norm(centers[i] - centers[j]) <= 1e-9 and np.allclose(first.R_CW, second.R_CW, atol=1e-9):
                raise ValueError(f"{path}: cameras '{first.name}' and '{second.name}' have the same pose (rotation "
                                 "and translation): one camera's calibration copied for another?")
    low, high = _PLAUSIBLE_SPREAD_M
    if not low <= spread <= high:
        if question is None:
            question = f"is the unit '{'mm' if unit == 'm' else 'm'}'?"
        message = (f"{path}: unit: with unit='{unit}' the cameras are a median {spread:.4g} m apart, "
                   f"implausible for a motion-capture rig ({low}-{high} m); {question}")
        if not force:
            raise ValueError(message + " (force_unit / --force-unit accepts it)")
        warnings.warn(message, CalibrationUnitWarning, stacklevel=3)


def read_text_calibration(folder: str | Path, *, metres_per_unit: float, image_size: tuple[int, int],
                          force_unit: bool = False) -> CameraRig:
    """Read a plain-text stereo calibration, as OpenCV stereo-calibration scripts write it (e.g.
    handpose3d's ``camera_parameters``): per camera ``c<i>.dat`` with ``intrinsic:`` and 3 rows of
    K, ``distortion:`` and one row of 5 coefficients, and ``rot_trans_c<i>.dat`` with ``R:`` and 3
    rows, ``T:`` and 3 rows of one value (world->camera). From a line starting with ``#`` on, a file
    is a comment (where such scripts append the camera-to-camera transform). Cameras are named
    ``c<i>``, in the order of ``i``.

    The files hold neither the image size nor the length unit (translations are in the calibration
    board's unit, e.g. its square size): the caller states both.

    Args:
        folder: the folder holding the files.
        metres_per_unit: the length of one unit of ``T`` in metres (> 0).
        image_size: (width, height) in pixels of every camera's images.
        force_unit: accept a rig whose size is implausible for ``metres_per_unit`` (with a warning).

    Raises:
        ValueError: naming the file, the block (``intrinsic``, ``distortion``, ``R``, ``T``) and
            what was expected; or the unit, as :func:`read_calibration` does.
    """
    folder = Path(folder)
    if not (isinstance(metres_per_unit, (int, float)) and np.isfinite(metres_per_unit) and metres_per_unit > 0):
        raise ValueError(f"metres_per_unit: expected a length in metres > 0, got {metres_per_unit!r}")
    width, height = (int(v) for v in image_size)
    if width < 1 or height < 1:
        raise ValueError(f"image_size: expected (width, height) in pixels >= 1, got {image_size!r}")
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder (expected c<i>.dat and rot_trans_c<i>.dat files)")
    indices = sorted(int(m.group(1)) for f in folder.iterdir() if (m := re.fullmatch(r"c(\d+)\.dat", f.name)))
    if not indices:
        raise ValueError(f"{folder}: no camera files c<i>.dat (e.g. c0.dat) found")
    cameras = []
    for i in indices:
        intrinsics, extrinsics = folder / f"c{i}.dat", folder / f"rot_trans_c{i}.dat"
        if not extrinsics.is_file():
            raise ValueError(f"{extrinsics}: file not found (the pose of the camera of {intrinsics.name})")
        blocks = _text_blocks(intrinsics)
        K = _text_block(blocks, intrinsics, "intrinsic", (3, 3))
        distortion = _text_block(blocks, intrinsics, "distortion", (1, 5))[0]
        _check_intrinsics(K, width, height, f"{intrinsics}: intrinsic")
        blocks = _text_blocks(extrinsics)
        R = _text_block(blocks, extrinsics, "R", (3, 3))
        if not _is_rotation(R):
            raise ValueError(f"{extrinsics}: R: the 3x3 matrix is not a rotation")
        T = _text_block(blocks, extrinsics, "T", (3, 1))[:, 0]
        cameras.append(Camera(name=f"c{i}", K=K, distortion=distortion, R_CW=R, p_CW=T * metres_per_unit,
                              image_size=(width, height)))
    rig = CameraRig(tuple(cameras))
    _check_unit_plausible(rig, f"{metres_per_unit:g} m", folder, force_unit,
                          question="what is the length of one calibration unit (e.g. the board's square) in metres?")
    return rig


def _text_blocks(path: Path) -> dict[str, tuple[int, list[list[float]]]]:
    """The labelled blocks of a plain-text calibration file: label -> (line number, rows of numbers)."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot be read ({getattr(error, 'strerror', None) or error})") from None
    blocks: dict[str, tuple[int, list[list[float]]]] = {}
    label = None
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if text.startswith("#"):
            break
        if not text:
            continue
        if match := re.fullmatch(r"(\w+):", text):
            label = match.group(1)
            if label in blocks:
                raise ValueError(f"{path}: line {number}: a second '{label}:' block")
            blocks[label] = (number, [])
            continue
        try:
            row = [float(v) for v in text.split()]
        except ValueError:
            raise ValueError(f"{path}: line {number}: expected numbers or a label such as 'R:', "
                             f"got {text!r}") from None
        if label is None:
            raise ValueError(f"{path}: line {number}: numbers before any label such as 'intrinsic:'")
        blocks[label][1].append(row)
    return blocks


def _text_block(blocks, path: Path, label: str, shape: tuple[int, int]) -> np.ndarray:
    if label not in blocks:
        raise ValueError(f"{path}: {label}: missing (expected a line '{label}:' and {shape[0]} rows "
                         f"of {shape[1]} numbers; has {sorted(blocks) or 'no blocks'})")
    line, rows = blocks[label]
    if len(rows) != shape[0] or any(len(r) != shape[1] for r in rows):
        raise ValueError(f"{path}: {label} (line {line}): expected {shape[0]} rows of {shape[1]} numbers, "
                         f"got rows of {[len(r) for r in rows]} numbers")
    array = np.array(rows, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{path}: {label} (line {line}): expected finite numbers, got {rows}")
    return array


def read_time_offsets(path: str | Path) -> dict[str, float]:
    """camera name -> ``time_offset_frames`` of a calibration TOML (0 where a camera has none; frames:
    the camera's frame f shows the scene at recording frame f + d, as a refined calibration writes
    them)."""
    data = load_toml(path)
    out = {}
    for key, table in data.items():
        if isinstance(table, dict) and "matrix" in table:
            value = table.get("time_offset_frames", 0.0)
            if not (_is_number(value) and np.isfinite(float(value))):
                raise ValueError(f"{path}: [{key}].time_offset_frames: expected a number of frames, got {value!r}")
            out[str(table.get("name", key))] = float(value)
    return out


def write_calibration(rig: CameraRig, path: str | Path, *, unit: Unit = "m",
                      flavour: Flavour = "anipose", time_offsets: dict[str, float] | None = None,
                      metadata: dict | None = None) -> None:
    """Write a rig as an anipose (``[cam_0]``…, 5 distortions) or Pose2Sim (tables named after the
    cameras, 4 distortions, ``fisheye = false``) TOML, atomically. Translations in ``unit``;
    ``time_offsets``: camera name -> ``time_offset_frames`` written in its table; ``metadata``: more
    entries of ``[metadata]``.

    Raises:
        ValueError: for an unknown unit or flavour, or Pose2Sim output of a camera with k3 != 0.
    """
    check_choice("unit", unit, Unit)
    check_choice("flavour", flavour, Flavour)
    document: dict = {}
    for i, camera in enumerate(rig):
        rvec, _ = cv2.Rodrigues(camera.R_CW)
        entry = {
            "name": camera.name,
            "size": [float(camera.image_size[0]), float(camera.image_size[1])],
            "matrix": camera.K.tolist(),
            "distortions": camera.distortion.tolist(),
            "rotation": rvec.ravel().tolist(),
            "translation": (camera.p_CW / UNITS[unit]).tolist(),
        }
        if time_offsets is not None and camera.name in time_offsets:
            entry["time_offset_frames"] = float(time_offsets[camera.name])
        if flavour == "pose2sim":
            if camera.distortion[4] != 0:
                raise ValueError(f"camera '{camera.name}': k3 = {camera.distortion[4]} cannot be "
                                 "written in the Pose2Sim flavour (4 coefficients)")
            entry["distortions"] = camera.distortion[:4].tolist()
            entry["fisheye"] = False
            document[camera.name] = entry
        else:
            document[f"cam_{i}"] = entry
    document["metadata"] = {"adjusted": False, "error": 0.0, **(metadata or {})}
    atomic_write_text(path, tomli_w.dumps(document))

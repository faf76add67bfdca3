"""Writing reconstructions for people and for other tools (all writes atomic).

- joint angles as CSV (time, then one column per coordinate: degrees, translations in m; then, where
  the method estimates them, each coordinate's standard deviation ``<coordinate>_sd`` in the same
  units) and as OpenSim ``.mot`` (inDegrees=yes, the angles only, with the coupled joints' angles
  that OpenSim's model has as coordinates of their own);
- model markers as OpenSim ``.trc`` (mm);
- the participant's scaled model, as OpenSim ``.osim`` and SDFormat ``.sdf``, with the fitted marker
  offsets: OpenSim loads the model, the ``.trc`` markers and the ``.mot`` motion together;
- scales, offsets, solver report and per-frame diagnostics as JSON;
- where the end-to-end fit refined the cameras, ``refined_calibration.toml`` (the calibration's own
  format, metres, each camera's ``time_offset_frames``) and ``cameras.csv`` (each camera's change);
- and a reader for the JSON, so a saved reconstruction can be loaded back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from drakehand.base.atomic_files import atomic_write_text
from drakehand.io.calibration import write_calibration
from drakehand.io.table_text import delimited, formatted_rows, json_text
from drakehand.model import ArmHandModel
from drakehand.model.opensim_model import to_osim
from drakehand.result import CameraFit, Reconstruction, RecordingFit, SolverReport


def angles_table(model: ArmHandModel, fit: RecordingFit, *, with_sd: bool = True) -> pd.DataFrame:
    """One row per frame: time (s) and every coordinate (deg; translations in m), frame_ok, then
    (``with_sd``, where the fit has them) the standard deviations ``<coordinate>_sd``."""
    if fit.coordinate_names != model.coordinate_names:
        raise ValueError(f"recording '{fit.name}': its coordinates are not the model's")
    data = {"time": fit.times}
    data.update(zip(fit.coordinate_names, model.to_display_units(fit.coordinates).T))
    data["frame_ok"] = fit.frame_ok
    if with_sd and fit.coordinate_sd is not None:
        data.update(zip((f"{n}_sd" for n in fit.coordinate_names), model.to_display_units(fit.coordinate_sd).T))
    return pd.DataFrame(data)


def write_angles_csv(model: ArmHandModel, fit: RecordingFit, path: str | Path) -> Path:
    return atomic_write_text(path, delimited(angles_table(model, fit), float_format="%.6g"))


def write_mot(model: ArmHandModel, fit: RecordingFit, path: str | Path) -> Path:
    """OpenSim motion file; failed frames are written as NaN (OpenSim reads them as missing). The
    coupled joints' angles follow the coordinates (deg), named as the ``.osim`` model's coordinates."""
    table = angles_table(model, fit, with_sd=False).drop(columns=["frame_ok"])
    for coupled in model.table.coupled_joints:
        table[coupled.name] = coupled.coefficient * table[coupled.coordinate] + coupled.offset
    header = (f"{Path(path).stem}\nversion=1\nnRows={len(table)}\nnColumns={table.shape[1]}\n"
              "inDegrees=yes\nendheader\n")
    return atomic_write_text(path, header + delimited(table, sep="\t", float_format="%.6f", na_rep="NaN"))


def write_trc(model: ArmHandModel, fit: RecordingFit, scales: np.ndarray, offsets: np.ndarray,
              path: str | Path, *, markers=None) -> Path:
    """OpenSim marker file of the model's markers along the fitted trajectory (mm)."""
    names = list(markers or model.marker_names)
    q = fit.coordinates
    valid = np.isfinite(q).all(axis=1)
    positions = np.full((len(q), len(names), 3), np.nan)
    if valid.any():
        positions[valid] = model.marker_kinematics(q[valid], scales, offsets, markers=names,
                                                   with_jacobians=False).positions
    return write_points_trc(names, fit.times, positions, path)


def write_points_trc(names: Sequence[str], times: np.ndarray, points_m: np.ndarray, path: str | Path, *,
                     decimals: int = 4) -> Path:
    """An OpenSim marker file (mm) of (F, M, 3) points in metres at (F,) times (s), NaN where missing."""
    F = len(times)
    rate = 1.0 / np.median(np.diff(times)) if F > 1 else 1.0
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{Path(path).name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:.6g}\t{rate:.6g}\t{F}\t{len(names)}\tmm\t{rate:.6g}\t1\t{F}",
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(len(names))),
        "",
    ]
    row = "%d\t%.6f\t" + "\t".join([f"%.{decimals}f"] * (3 * len(names)))
    mm = np.where(np.isfinite(points_m), 1e3 * points_m, np.nan).reshape(F, -1)  # (infinities: NaN too)
    rows = ((f + 1, t, *values) for f, (t, values) in enumerate(zip(times.tolist(), mm.tolist())))
    lines += formatted_rows(row, rows, "NaN")
    return atomic_write_text(path, "\n".join(lines) + "\n")


def write_reconstruction_outputs(model: ArmHandModel, result: Reconstruction, folder: str | Path
                                 ) -> Path:
    """Every output of a reconstruction under ``folder/<method>/``: per recording angles (.csv,
    .mot) and model markers (.trc), the scaled model (``scaled_model.osim``, ``scaled_model.sdf``)
    and reconstruction.json. Returns that folder."""
    folder = Path(folder) / result.method
    name = f"{model.table.name}_{result.participant}_{result.method}"
    atomic_write_text(folder / "scaled_model.osim", to_osim(model.table, scales=result.scales,
                                                            marker_offsets=result.offsets, model_name=name))
    atomic_write_text(folder / "scaled_model.sdf", model.table.to_sdformat(scales=result.scales,
                                                                           marker_offsets=result.offsets,
                                                                           model_name=name))
    for fit in result.recordings:
        write_angles_csv(model, fit, folder / f"{fit.name}_angles.csv")
        write_mot(model, fit, folder / f"{fit.name}.mot")
        write_trc(model, fit, result.scales, result.offsets, folder / f"{fit.name}_markers.trc")
    write_reconstruction_json(result, folder / "reconstruction.json")
    if result.cameras is not None:
        write_camera_outputs(result.cameras, folder)
    return folder


def cameras_table(cameras: CameraFit) -> pd.DataFrame:
    """One row per camera: its change (deg, mm, %) and standard deviations given the body, its median
    reprojection error (px) with the given and the refined calibration, and its time offset (frames,
    the median over the recordings)."""
    changes, sd = cameras.changes, cameras.change_sd
    offsets = np.median(np.stack(list(cameras.time_offsets.values())), axis=0)
    return pd.DataFrame({
        "camera": list(cameras.given.names), "rotation_deg": changes[:, 0], "rotation_sd_deg": sd[:, 0],
        "centre_mm": changes[:, 1], "centre_sd_mm": sd[:, 1], "focal_percent": changes[:, 2],
        "focal_sd_percent": sd[:, 2], "reprojection_given_px": cameras.reprojection_before_px,
        "reprojection_refined_px": cameras.reprojection_after_px, "time_offset_frames": offsets,
        "moved": [n in cameras.moved for n in cameras.given.names]})


def write_camera_outputs(cameras: CameraFit, folder: str | Path) -> None:
    """``refined_calibration.toml`` (the refined cameras, metres, with each camera's
    ``time_offset_frames``: the median over the recordings, each recording's under
    ``[metadata.time_offsets_by_recording]``) and ``cameras.csv`` (:func:`cameras_table`) in ``folder``."""
    folder = Path(folder)
    offsets = {n: np.asarray(d, float) for n, d in cameras.time_offsets.items()}
    median = np.median(np.stack(list(offsets.values())), axis=0)
    write_calibration(cameras.refined, folder / "refined_calibration.toml", unit="m",
                      time_offsets=dict(zip(cameras.refined.names, median.tolist())),
                      metadata={"refined_by": "drakehand fit", "time_offsets_by_recording": {
                          n: d.tolist() for n, d in offsets.items()}})
    atomic_write_text(folder / "cameras.csv", cameras_table(cameras).to_csv(index=False, float_format="%.6g"))


SCHEMA = "drakehand.reconstruction/5"  # changes whenever the document's fields change


def results_salt() -> str:
    """What every saved result depends on besides its inputs: the package version (a source tree
    that is not installed counts as "source") and the result schema."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        package = version("drakehand")
    except PackageNotFoundError:
        package = "source"
    return f"{package}:{SCHEMA}"


def reconstruction_to_json(result: Reconstruction) -> str:
    """Everything in a Reconstruction, as JSON (angles in radians, as in the Python object)."""
    def array(a):
        return np.where(np.isfinite(a), a, None).tolist() if np.size(a) else []

    def optional(a):
        return None if a is None else array(a)

    document = {
        "schema": SCHEMA,
        "method": result.method, "participant": result.participant, "side": result.side,
        "scale_group_names": list(result.scale_group_names), "scales": result.scales.tolist(),
        "marker_names": list(result.marker_names), "offsets_m": result.offsets.tolist(),
        "scale_sd": optional(result.scale_sd), "offset_sd_m": optional(result.offset_sd),
        "report": result.report.__dict__,
        "recordings": [{
            "name": f.name, "status": f.status, "message": f.message, "held": list(f.held),
            "warnings": list(f.warnings),
            "times": f.times.tolist(), "coordinate_names": list(f.coordinate_names),
            "coordinates": array(f.coordinates), "coordinate_sd": optional(f.coordinate_sd),
            "frame_ok": f.frame_ok.tolist(),
            "diagnostics": {k: array(v) for k, v in f.diagnostics.items()},
        } for f in result.recordings],
    }
    return json_text(document)


def write_reconstruction_json(result: Reconstruction, path: str | Path) -> Path:
    return atomic_write_text(path, reconstruction_to_json(result))


def read_reconstruction_json(path: str | Path) -> Reconstruction:
    """Load a reconstruction written by :func:`write_reconstruction_json`.

    Raises:
        ValueError: naming the file and the missing or malformed field (a truncated or foreign
            file, or one of an older schema, is an error, never a partial result).
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        raise ValueError(f"{path}: not a readable reconstruction JSON ({type(error).__name__}: {error})") from None
    if not isinstance(document, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(document).__name__}")
    if document.get("schema") != SCHEMA:
        raise ValueError(f"{path}: schema: expected {SCHEMA!r}, got {document.get('schema')!r} (written by "
                         "another version of drakehand: run the fit again)")

    def need(d, key, where, kind=None):
        if not isinstance(d, dict) or key not in d:
            raise ValueError(f"{path}: {where}: missing field '{key}'")
        if kind is not None and not isinstance(d[key], kind):
            raise ValueError(f"{path}: {where}.{key}: expected {kind.__name__}, got {type(d[key]).__name__}")
        return d[key]

    def optional(d, key, where):
        value = need(d, key, where)
        if value is None:
            return None
        if not isinstance(value, list):
            raise ValueError(f"{path}: {where}.{key}: expected a list or null, got {type(value).__name__}")
        return array(value, f"{where}.{key}")

    def array(value, where):
        try:
            if value and isinstance(value[0], list):
                return np.array([[np.nan if v is None else v for v in row] for row in value], float)
            return np.array([np.nan if v is None else v for v in value], float)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {where}: expected numbers (null for missing)") from None

    try:
        fits = []
        for i, rec in enumerate(need(document, "recordings", "top level", list)):
            where = f"recordings[{i}]"
            diagnostics = need(rec, "diagnostics", where, dict)
            fits.append(RecordingFit(
                name=need(rec, "name", where, str), times=array(need(rec, "times", where, list), where + ".times"),
                coordinates=array(need(rec, "coordinates", where, list), where + ".coordinates"),
                coordinate_names=tuple(need(rec, "coordinate_names", where, list)),
                frame_ok=np.array(need(rec, "frame_ok", where, list), bool),
                diagnostics={k: array(v, f"{where}.diagnostics.{k}") for k, v in diagnostics.items()},
                status=need(rec, "status", where, str), message=need(rec, "message", where, str),
                held=tuple(need(rec, "held", where, list)),
                warnings=tuple(need(rec, "warnings", where, list)),
                coordinate_sd=optional(rec, "coordinate_sd", where)))
        report = SolverReport(**need(document, "report", "top level", dict))
        return Reconstruction(
            method=need(document, "method", "top level", str),
            participant=need(document, "participant", "top level", str),
            side=need(document, "side", "top level", str),
            scale_group_names=tuple(need(document, "scale_group_names", "top level", list)),
            scales=array(need(document, "scales", "top level", list), "scales"),
            marker_names=tuple(need(document, "marker_names", "top level", list)),
            offsets=array(need(document, "offsets_m", "top level", list), "offsets_m"),
            recordings=tuple(fits), report=report,
            scale_sd=optional(document, "scale_sd", "top level"),
            offset_sd=optional(document, "offset_sd_m", "top level"))
    except (TypeError, ValueError) as error:
        message = str(error)
        raise ValueError(message if message.startswith(str(path)) else f"{path}: {message}") from None

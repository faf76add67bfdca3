"""OpenSim's ``InverseKinematicsTool`` as a back end of the per-frame IK (the ``opensim`` extra).

The same problem as the other back ends (:mod:`drakehand.two_stage.inverse_kinematics`):
    min_q  sum_m w_m |p_m(q) - t_m|^2   s.t.  joint limits (and the coupling),
on the participant's scaled model rendered as ``.osim`` (:mod:`drakehand.model.opensim_model`:
the same model, to 1e-10 m), with OpenSim's own machinery: the targets as a ``.trc`` (mm, NaN =
missing), one ``IKMarkerTask`` per marker with its weight, the coordinates clamped to the joint
limits, the couplings as enforced ``CoordinateCouplerConstraint``s (constraint weight infinite),
held coordinates locked, and the thorax locked for the frames after
``IKConfig.lock_thorax_after_frames`` (a second run of the tool with the thorax at the last free
frame's pose, as the reference study locked it). The first frame starts from ``q_start`` (the
model's default pose), each next one from the previous solution (OpenSim's own warm start).

OpenSim's accuracy follows ``IKConfig.tolerance`` (:func:`opensim_accuracy`); it bounds the change
of the cost (m^2), so at OpenSim's default of 1e-5 a frame stops about 1 mm short of clean targets.
The tool does not report iterations (0 here); a frame it leaves out or returns non-finite fails.
Its files (model, markers, setup XML, motion, marker errors) stay in ``work_dir`` when given, so
a user can rerun the exact same IK in OpenSim.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from drakehand.io.results_files import write_points_trc
from drakehand.model import ArmHandModel
from drakehand.model.opensim_model import to_osim

_DT = 0.01  # s between the frames handed to OpenSim (its times are labels only here)


def import_opensim():
    """The ``opensim`` package, or a ValueError saying how to install it."""
    try:
        import opensim
    except ImportError:
        raise ValueError("solver 'opensim': the opensim package is not installed "
                         "(pip install 'drakehand[opensim]')") from None
    return opensim


def solve_opensim(model: ArmHandModel, targets: np.ndarray, marker_names: Sequence[str], weights: np.ndarray,
                  scales: np.ndarray, offsets: np.ndarray, *, q_start: np.ndarray, held: np.ndarray,
                  lock_after: int | None, first: int, tolerance: float, work_dir: str | Path | None = None):
    """IK of (F, M, 3) targets (m, NaN = missing) with OpenSim. Returns q (F, n_coordinates; NaN
    where OpenSim gave nothing), cost (F,) = sum w |p - t|^2 (m^2), iterations (F,) zeros, success (F,)."""
    opensim = import_opensim()
    F = targets.shape[0]
    observed = np.isfinite(targets).all(axis=-1) & (weights > 0)
    used = np.flatnonzero(observed.any(axis=0))
    used_names = [marker_names[m] for m in used]
    # OpenSim's marker goal is not defined on a frame without markers: such frames are left out
    frames = np.flatnonzero(observed.any(axis=1))
    split = F if lock_after is None else first + lock_after
    runs = [("free", frames[frames < split]), ("thorax_locked", frames[frames >= split])]
    q = np.full((F, model.n_coordinates), np.nan)
    thorax = np.r_[model.base_translation_index, model.base_rotation_index]
    with tempfile.TemporaryDirectory(prefix="drakehand-opensim-") as scratch:
        folder = Path(work_dir) if work_dir is not None else Path(scratch)
        folder.mkdir(parents=True, exist_ok=True)
        with _opensim_output_to(folder / "opensim.log", opensim):
            for label, run in runs:
                if not run.size:
                    continue
                guess, hold = q_start, held.copy()
                if label == "thorax_locked":  # from the last free frame, the thorax held there
                    solved = np.flatnonzero(np.isfinite(q).all(axis=1))
                    guess = q[solved[-1]] if solved.size else q_start
                    hold[thorax] = True
                osim = folder / f"model_{label}.osim"
                osim.write_text(to_osim(model.table, scales=scales, marker_offsets=offsets,
                                        default_values=dict(zip(model.coordinate_names, map(float, guess))),
                                        locked=[model.coordinate_names[i] for i in np.flatnonzero(hold)]))
                trc = write_points_trc(used_names, run * _DT, targets[run][:, used], folder / f"targets_{label}.trc",
                                       decimals=6)
                motion = _run_tool(opensim, folder, label, osim, trc, used_names, weights[used],
                                   run[0], run[-1], tolerance)
                q[run] = _read_motion(model, motion, len(run))
    success = np.isfinite(q).all(axis=1)
    positions = model.marker_kinematics(np.nan_to_num(q), scales, offsets, markers=list(marker_names),
                                        with_jacobians=False).positions
    squared = np.where(observed, np.sum((positions - np.nan_to_num(targets)) ** 2, axis=-1), 0.0)
    cost = np.where(success, (squared * weights).sum(axis=1), np.nan)
    return q, cost, np.zeros(F, int), success


@contextlib.contextmanager
def _opensim_output_to(log: Path, opensim):
    """OpenSim's messages go to ``log`` for the duration: its log (one line per frame; OpenSim
    would otherwise write ``opensim.log`` into the working folder) and the model summary it prints
    on the C++ standard output. The log level and the standard output are restored; OpenSim's file
    log stays off afterwards (``opensim.Logger.addFileSink`` turns it on again)."""
    level = opensim.Logger.getLevelString()
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        opensim.Logger.addFileSink(str(log))
        with open(log.with_name(log.stem + "_stdout.log"), "ab") as sink:
            os.dup2(sink.fileno(), 1)
            opensim.Logger.setLevelString("warn")
            yield
    finally:
        opensim.Logger.setLevelString(level)
        opensim.Logger.removeFileSink()
        os.dup2(saved, 1)
        os.close(saved)


def opensim_accuracy(tolerance: float) -> float:
    """OpenSim's IK accuracy for ``IKConfig.tolerance``: SNOPT's optimality tolerance of the same
    setting, sqrt(tolerance) / 10 (1e-5 at the default 1e-8, OpenSim's own default), never below
    1e-6: tighter, OpenSim's assembler with the coupler constraints runs 50 times slower (0.1 frames/s
    at 1e-7) without reaching the optimum sooner (``tools/bench_opensim.py``)."""
    return float(max(tolerance, 1e-10) ** 0.5 / 10)


def _run_tool(opensim, folder: Path, label: str, osim: Path, trc: Path, names: Sequence[str],
              weights: np.ndarray, first: int, last: int, tolerance: float) -> Path:
    tool = opensim.InverseKinematicsTool()
    tool.setName(label)
    tool.set_model_file(str(osim))
    tool.setMarkerDataFileName(str(trc))
    tool.setStartTime(first * _DT)
    tool.setEndTime(last * _DT)
    tool.setResultsDir(str(folder))
    tool.setOutputMotionFileName(str(folder / f"{label}.mot"))
    tool.set_report_errors(True)
    tool.set_accuracy(opensim_accuracy(tolerance))
    tasks = tool.getIKTaskSet()
    for name, weight in zip(names, weights):
        task = opensim.IKMarkerTask()
        task.setName(name)
        task.setApply(True)
        task.setWeight(float(weight))
        tasks.cloneAndAppend(task)
    tool.printToXML(str(folder / f"{label}_setup.xml"))  # the same run, for OpenSim's own tools
    if not tool.run():
        raise RuntimeError(f"OpenSim's InverseKinematicsTool failed on frames {first}-{last}")
    return folder / f"{label}.mot"


def _read_motion(model: ArmHandModel, path: Path, frames: int) -> np.ndarray:
    """(frames, n_coordinates) rad / m from the tool's .mot (degrees for rotations)."""
    lines = path.read_text().splitlines()
    header = next(i for i, line in enumerate(lines) if line.strip() == "endheader")
    in_degrees = any(line.strip().lower() == "indegrees=yes" for line in lines[:header])
    columns = lines[header + 1].split("\t")
    rows = np.array([[float(v) for v in line.split("\t")] for line in lines[header + 2:] if line.strip()])
    if rows.shape[0] != frames:
        raise RuntimeError(f"{path}: OpenSim solved {rows.shape[0]} of {frames} frames")
    index = [columns.index(name) for name in model.coordinate_names]
    q = rows[:, index]
    if in_degrees:
        rotation = np.array([c.kind == "rotation" for c in model.table.coordinates])
        q[:, rotation] = np.radians(q[:, rotation])
    return q

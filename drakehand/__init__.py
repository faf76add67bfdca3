"""drakehand: biomechanics-aware multi-view markerless motion capture of the arm and hand.

The public API, importable from here (loaded on first use, so ``import drakehand`` stays light)::

    from drakehand import (load_model, read_calibration, read_keypoints, load_keypoint_map,
                           fit_two_stage, fit_end_to_end)

    model = load_model("right")
    rig = read_calibration("calibration.toml", unit="mm")
    keypoints = read_keypoints("trial_1/", fps=30).to_markers(model, load_keypoint_map("coco_wholebody133"))
    two_stage = fit_two_stage(model, rig, {"trial_1": keypoints})
    end_to_end = fit_end_to_end(model, rig, {"trial_1": keypoints}, initial=two_stage)

Files with several people in view: ``read_recording(model, rig, "trial_1/", fps=30,
keypoint_map="coco_wholebody133")`` finds the participant across the calibrated views and in time
(``read_participant`` also returns how, ``associate`` works on ``read_instances``' people).

The end-to-end fit as a Drake ``MathematicalProgram`` that takes your own costs and constraints::

    program = build_program(problem, start=(q0, scales0, offsets0))   # problem: EndToEndProblem
    add_marker_distance(program, "index_tip", points=centres, lower=radius, upper=radius)
    result = solve_program(program, "al")   # or "snopt", "ipopt"; "lm" without constraints
    result.is_success(), result.GetSolution(program.q[0]), result.kkt

The folders are the pipeline, in layers (bottom up; a layer imports only the ones below it):
``base`` (the shared mechanics: strict TOML, atomic files, locations, natural order, the
keypoint-map type, the fork pool); ``model`` with the shared types ``camera``, ``keypoints``,
``result`` (and ``health`` above the model); ``io`` (files in and out of those types); the
methods ``two_stage`` and ``end_to_end`` (with ``side_assignment``, which both use, ``synthetic``,
which makes studies with ground truth, and ``detect``); ``study`` and ``viz``; the CLI on top.
"""

from __future__ import annotations

import importlib
import importlib.machinery
from pathlib import Path

__version__ = "0.1.0"


def _check_compiled_extensions() -> None:
    """A source checkout whose compiled extensions (``*.pyx``) are not built fails here, saying
    what to do, rather than with an import error deep inside the model."""
    for source in Path(__file__).parent.rglob("*.pyx"):
        if not any(source.with_suffix(s).is_file() for s in importlib.machinery.EXTENSION_SUFFIXES):
            raise ImportError(f"drakehand: the compiled extension {source.stem} is not built "
                              f"in this source checkout ({source.parent}): run `pip install -e .` in the checkout")


_check_compiled_extensions()

# Public name -> the module that defines it.
_PUBLIC = {
    "ArmHandModel": "drakehand.model",
    "load_model": "drakehand.model",
    "Camera": "drakehand.camera",
    "CameraRig": "drakehand.camera",
    "Keypoints2D": "drakehand.keypoints",
    "Reconstruction": "drakehand.result",
    "RecordingFit": "drakehand.result",
    "SolverReport": "drakehand.result",
    "read_calibration": "drakehand.io.calibration",
    "write_calibration": "drakehand.io.calibration",
    "read_keypoints": "drakehand.io.keypoint_files",
    "read_instances": "drakehand.io.keypoint_files",
    "read_recording": "drakehand.io.keypoint_files",
    "read_participant": "drakehand.io.keypoint_files",
    "Instances2D": "drakehand.instances",
    "AssociationConfig": "drakehand.association",
    "associate": "drakehand.association",
    "load_keypoint_map": "drakehand.io.keypoint_maps",
    "read_reconstruction_json": "drakehand.io.results_files",
    "write_reconstruction_outputs": "drakehand.io.results_files",
    "TwoStageConfig": "drakehand.two_stage",
    "fit_two_stage": "drakehand.two_stage",
    "EndToEndConfig": "drakehand.end_to_end",
    "EndToEndProblem": "drakehand.end_to_end",
    "fit_end_to_end": "drakehand.end_to_end",
    "build_program": "drakehand.end_to_end.program_lowering",
    "add_marker_distance": "drakehand.end_to_end.frame_constraints",
    "solve_program": "drakehand.end_to_end.program_solver",
    "ProgramResult": "drakehand.end_to_end.program_result",
    "MethodsConfig": "drakehand.study.methods_config",
    "load_methods_config": "drakehand.study.methods_config",
    "StudyManifest": "drakehand.study.manifest",
    "run_study": "drakehand.study.runner",
    "show_reconstructions": "drakehand.viz.meshcat_scene",
}
__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        return value
    raise AttributeError(f"module 'drakehand' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))

"""Meshcat scenes of reconstructions: the posed arm and hand of one or several results (end-to-end,
two-stage, ground truth) in distinct colours, their markers, triangulated points, keypoint rays
and camera frusta, played back with Meshcat's animation controls and exportable as one
self-contained HTML file (``Meshcat.StaticHtml``) that opens offline.

Meshcat binds to localhost. Pass an existing ``meshcat`` to draw into a live session (e.g. a
notebook's); otherwise one is started on a free port.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from drakehand.base.atomic_files import atomic_write_text
from drakehand.camera import CameraRig
from drakehand.keypoints import Keypoints2D
from drakehand.model import ArmHandModel
from drakehand.result import Reconstruction

COLORS = {  # RGBA
    "end_to_end": (0.12, 0.47, 0.71, 1.0),
    "two_stage": (1.0, 0.5, 0.05, 1.0),
    "truth": (0.2, 0.7, 0.3, 0.6),
}


@dataclass(frozen=True)
class Pose:
    """One trajectory to show: a label, (F, n_coordinates) coordinates, scales
    (n_scale_groups,), offsets (n_markers, 3) m, RGBA."""

    label: str
    coordinates: np.ndarray
    scales: np.ndarray
    offsets: np.ndarray
    color: tuple

    @classmethod
    def from_reconstruction(cls, result: Reconstruction, recording: str, color=None) -> "Pose":
        fit = result.recording(recording)
        return cls(result.method, fit.coordinates, result.scales, result.offsets,
                   tuple(color or COLORS.get(result.method, (0.6, 0.6, 0.6, 1.0))))


def start_meshcat(port: int | None = None):
    """A Meshcat server on localhost (a free port unless ``port`` is given)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = "localhost"
    if port is not None:
        params.port = port
    return Meshcat(params)


def show_poses(model: ArmHandModel, poses: Sequence[Pose], times: np.ndarray, *, meshcat=None,
               rig: CameraRig | None = None, keypoints: Keypoints2D | None = None,
               points_W: np.ndarray | None = None, rays_frame: int | None = None,
               frame_step: int = 1, side_by_side_m: float = 0.0, html_path: str | Path | None = None):
    """Draw and animate ``poses`` (each a separately scaled copy of the model in its colour).

    Args:
        times: (F,) seconds.
        rig: draw camera frusta (and, with keypoints, rays of frame ``rays_frame``).
        keypoints: observed keypoints named after model markers, for the rays.
        points_W: (F, K, 3) triangulated points to animate as small grey spheres.
        frame_step: animate every n-th frame.
        side_by_side_m: place pose k shifted by k times this along world y (0: overlaid).
        html_path: also write the recording as a self-contained HTML file.

    Returns:
        the Meshcat instance (its ``web_url()`` serves the live scene).
    """
    from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, Rgba, Sphere
    from pydrake.math import RigidTransform
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
    from pydrake.multibody.tree import RpyFloatingJoint
    from pydrake.systems.framework import DiagramBuilder

    meshcat = meshcat or start_meshcat()
    meshcat.Delete()
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
    instances = []
    for k, pose in enumerate(poses):
        text = model.table.to_sdformat(scales=pose.scales, marker_offsets=pose.offsets,
                                       model_name=f"{pose.label}_{k}", color=pose.color)
        (instance,) = Parser(plant).AddModelsFromString(text, "sdf")
        root = plant.GetBodyByName(model.table.segments[0].name, instance)
        plant.AddJoint(RpyFloatingJoint(f"{pose.label}_{k}_thorax", plant.world_frame(), root.body_frame()))
        instances.append(instance)
    plant.Finalize()
    params = MeshcatVisualizerParams()
    params.prefix = "model"
    MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, params)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    # The scaled copies are new plants: map coordinates through each copy's own joints.
    layout = [_position_layout(model, plant, instance, f"{pose.label}_{k}_thorax")
              for k, (pose, instance) in enumerate(zip(poses, instances))]
    markers = []
    for k, pose in enumerate(poses):
        for m in model.marker_names:
            path = f"markers/{pose.label}_{k}/{m}"
            meshcat.SetObject(path, Sphere(0.006), Rgba(*pose.color[:3], 1.0))
            markers.append(path)
    if points_W is not None:
        for j in range(points_W.shape[1]):
            meshcat.SetObject(f"points/{j}", Sphere(0.005), Rgba(0.4, 0.4, 0.4, 1.0))
    if rig is not None:
        _draw_cameras(meshcat, rig)
        if keypoints is not None and rays_frame is not None:
            _draw_rays(meshcat, rig, keypoints, rays_frame)

    frames = range(0, len(times), max(1, frame_step))
    fps = float(1.0 / np.median(np.diff(times)) / frame_step) if len(times) > 1 else 30.0
    meshcat.StartRecording(frames_per_second=fps, set_visualizations_while_recording=False)
    shifts = [np.array([0.0, k * side_by_side_m, 0.0]) for k in range(len(poses))]
    kinematics = [model.marker_kinematics(np.nan_to_num(pose.coordinates), pose.scales, pose.offsets,
                                          with_jacobians=False).positions + shift
                  for pose, shift in zip(poses, shifts)]
    translation = model.base_translation_index
    for f in frames:
        t = float(times[f])
        context.SetTime(t)
        q = np.zeros(plant.num_positions())
        for pose, (rows, cols), shift in zip(poses, layout, shifts):
            coordinates = np.nan_to_num(pose.coordinates[f]).copy()
            coordinates[translation] += shift  # the floating joint's parent is the world frame
            values = model.plant_positions_from_coordinates(coordinates)
            q[rows] = values[cols]
        plant.SetPositions(plant_context, q)
        diagram.ForcedPublish(context)
        for k, pose in enumerate(poses):
            valid = np.isfinite(pose.coordinates[f]).all()
            for i, m in enumerate(model.marker_names):
                meshcat.SetProperty(f"markers/{pose.label}_{k}/{m}", "visible", bool(valid), t)
                meshcat.SetTransform(f"markers/{pose.label}_{k}/{m}", RigidTransform(kinematics[k][f, i]), t)
        if points_W is not None:
            for j, p in enumerate(points_W[f]):
                visible = bool(np.isfinite(p).all())
                meshcat.SetProperty(f"points/{j}", "visible", visible, t)
                if visible:
                    meshcat.SetTransform(f"points/{j}", RigidTransform(p), t)
    meshcat.StopRecording()
    meshcat.PublishRecording()
    valid = [k[np.isfinite(k).all(axis=(1, 2))] for k in kinematics]
    center = np.mean([v.reshape(-1, 3).mean(axis=0) for v in valid if len(v)], axis=0) if any(
        len(v) for v in valid) else np.zeros(3)
    meshcat.SetCameraPose(center + np.array([1.1, -1.1, 0.5]), center)
    if html_path is not None:
        atomic_write_text(html_path, meshcat.StaticHtml())
    return meshcat


def show_reconstructions(model: ArmHandModel, results: Sequence[Reconstruction], recording: str, *,
                         truth: np.ndarray | None = None, meshcat=None, **kwargs):
    """Overlay several reconstructions of one recording (and the true coordinates, if known)."""
    poses = [Pose.from_reconstruction(r, recording) for r in results]
    if truth is not None:
        if "true_scales" not in kwargs or "true_offsets" not in kwargs:
            raise ValueError("truth: the true pose needs its true_scales and true_offsets as well")
        true_scales, true_offsets = kwargs.pop("true_scales"), kwargs.pop("true_offsets")
        poses.append(Pose("truth", np.asarray(truth), true_scales, true_offsets, COLORS["truth"]))
    times = results[0].recording(recording).times
    return show_poses(model, poses, times, meshcat=meshcat, **kwargs)


def _position_layout(model: ArmHandModel, plant, instance, thorax_joint: str):
    """Indices (rows in the viewer plant, cols in the model's plant positions) per joint."""
    rows, cols = [], []
    source = model.plant
    for index in source.GetJointIndices():
        joint = source.get_joint(index)
        name = joint.name()
        target = (plant.GetJointByName(thorax_joint) if name == model.floating_joint_name
                  else plant.GetJointByName(name, instance))
        for k in range(joint.num_positions()):
            rows.append(target.position_start() + k)
            cols.append(joint.position_start() + k)
    return np.array(rows), np.array(cols)


def _draw_cameras(meshcat, rig: CameraRig, depth: float = 0.25) -> None:
    from pydrake.geometry import Rgba
    for camera in rig:
        w, h = camera.image_size
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        K = camera.K
        rays = np.c_[(corners - K[:2, 2]) / np.diag(K)[:2], np.ones(4)] * depth
        R_WC = camera.R_CW.T
        c = camera.center_W
        points = c + rays @ R_WC.T
        start = np.repeat(c[None], 4, axis=0).tolist() + points.tolist()
        end = points.tolist() + np.roll(points, -1, axis=0).tolist()
        meshcat.SetLineSegments(f"cameras/{camera.name}", np.array(start).T, np.array(end).T, 2.0,
                                Rgba(0.2, 0.2, 0.2, 1.0))


def _draw_rays(meshcat, rig: CameraRig, keypoints: Keypoints2D, frame: int, length: float = 1.8) -> None:
    from pydrake.geometry import Rgba
    for c, camera in enumerate(rig):
        observed = keypoints.observed(0.25)[c, frame]
        if not observed.any():
            continue
        origin, directions = camera.rays(keypoints.uv[c, frame][observed])
        ok = np.isfinite(directions).all(axis=1)
        start = np.repeat(origin[None], ok.sum(), axis=0)
        end = origin + length * directions[ok]
        meshcat.SetLineSegments(f"rays/{camera.name}", start.T, end.T, 1.0, Rgba(0.5, 0.5, 0.9, 0.5))

"""Writing a synthetic study to disk in the real input formats, with its ground truth beside it.

Layout of the folder::

    calibration.toml            anipose TOML, translations in millimetres
    keypoints/<recording>/<camera>.json
                                MMPose video predictions (meta_info names the keypoints)
    truth/<recording>.npz       coordinates (F, n_coordinates), markers_W (F, M, 3),
                                posture_hold (F,), occluded (C, F, K)
    truth/<participant>.npz     scales (n_scale_groups,), offsets (n_markers, 3)
    manifest.toml               the study manifest read by drakehand.study
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomli_w

from drakehand.base.atomic_files import atomic_write, atomic_write_text
from drakehand.io.calibration import write_calibration
from drakehand.io.pose_json import write_mmpose_predictions
from drakehand.synthetic.study import SyntheticStudy


def write_synthetic_study(study: SyntheticStudy, folder: str | Path, *, name: str = "synthetic") -> Path:
    """Write ``study`` under ``folder``; returns the manifest's path."""
    folder = Path(folder)
    write_calibration(study.rig, folder / "calibration.toml", unit="mm")
    recordings = []
    for rec in study.recordings:
        write_mmpose_predictions(rec.keypoints, folder / "keypoints" / rec.name)
        _write_npz(folder / "truth" / f"{rec.name}.npz", coordinates=rec.coordinates,
                   markers_W=rec.markers_W, posture_hold=rec.posture_hold, occluded=rec.occluded)
        recordings.append({"participant": rec.participant, "name": rec.name, "task": rec.task,
                           "paradigm": rec.paradigm, "keypoints": f"keypoints/{rec.name}",
                           "truth": f"truth/{rec.name}.npz"})
    participants = []
    for p in study.participants:
        _write_npz(folder / "truth" / f"{p.name}.npz", scales=p.scales, offsets=p.offsets)
        participants.append({"name": p.name, "truth": f"truth/{p.name}.npz"})
    fps = study.recordings[0].keypoints.fps if study.recordings else 30.0
    manifest = {"study": {"name": name, "side": study.side, "calibration": "calibration.toml",
                          "unit": "mm", "fps": fps, "keypoint_map": study.keypoint_convention},
                "participants": participants, "recordings": recordings}
    return atomic_write_text(folder / "manifest.toml", tomli_w.dumps(manifest))


def _write_npz(path: Path, **arrays) -> Path:
    def write(p: Path):
        with open(p, "wb") as f:
            np.savez_compressed(f, **arrays)
    return atomic_write(path, write)

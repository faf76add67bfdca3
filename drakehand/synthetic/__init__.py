"""Synthetic studies with exact ground truth: participants, the reference study's 11 tasks and three
bimanual ones, a camera rig, realistic detections (noise, outliers, confidences, left-right swaps,
occlusion by the object and the other arm), and their writing to disk in the real input formats.

- :mod:`drakehand.synthetic.tasks`: task motions;  :mod:`drakehand.synthetic.rig`: cameras;
- :mod:`drakehand.synthetic.objects`, :mod:`drakehand.synthetic.shapes`: objects and occlusion;
- :mod:`drakehand.synthetic.arm_occlusion`: one arm hiding the other's markers;
- :mod:`drakehand.synthetic.detections`: detector-like keypoints;
- :mod:`drakehand.synthetic.study`: participants, recordings, studies;
- :mod:`drakehand.synthetic.files`: a study as calibration, keypoint files, truth and manifest.
"""

from drakehand.synthetic.detections import KeypointNoise, simulate_detections
from drakehand.synthetic.files import write_synthetic_study
from drakehand.synthetic.objects import SyntheticObject, occlusion_mask
from drakehand.synthetic.rig import WORKSPACE_CENTER_W, make_rig
from drakehand.synthetic.study import (
                                       Participant,
                                       SyntheticRecording,
                                       SyntheticStudy,
                                       make_participant,
                                       make_study,
                                       simulate_recording,
)
from drakehand.synthetic.tasks import (
                                       ALL_TASKS,
                                       BIMANUAL_TASKS,
                                       OBJECT_TASKS,
                                       POSTURE_TASKS,
                                       TASKS,
                                       paradigm_of,
                                       task_coordinates,
)

__all__ = ["ALL_TASKS", "BIMANUAL_TASKS", "KeypointNoise", "OBJECT_TASKS", "POSTURE_TASKS", "Participant",
           "SyntheticObject",
           "WORKSPACE_CENTER_W", "SyntheticRecording", "SyntheticStudy", "TASKS", "make_participant", "make_rig",
           "make_study", "occlusion_mask", "paradigm_of", "simulate_detections",
           "simulate_recording", "task_coordinates", "write_synthetic_study"]

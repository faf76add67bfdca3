"""The arm + hand model: the parameter table rendered to SDFormat, the Drake ``MultibodyPlant``,
batched marker kinematics with exact Jacobians, and the projection of its markers into cameras.

- :mod:`drakehand.model.table`: the parameter table (segments, joints, limits, couplings, markers)
  and its SDFormat rendering;
- :mod:`drakehand.model.arm_hand`: :class:`ArmHandModel`, the plant and the batched kinematics;
- :mod:`drakehand.model.reprojection`: model markers seen by a camera rig, and the reprojection
  error both methods report;
- :mod:`drakehand.model.data_files`: where the shipped data files are.
"""

from drakehand.model.arm_hand import ArmHandModel, MarkerKinematics, load_model
from drakehand.model.table import ModelTable

__all__ = ["ArmHandModel", "MarkerKinematics", "ModelTable", "load_model"]

"""The package's compiled extensions (everything else is in pyproject.toml): the kinematic
Jacobian's revolute columns (drakehand.model.arm_hand) and the reprojection term's pass
(drakehand.end_to_end.reprojection_kernels)."""

from setuptools import Extension, setup

EXTENSIONS = ("drakehand.model._kinematics_kernel", "drakehand.end_to_end._reprojection_kernel")

setup(ext_modules=[Extension(name, [name.replace(".", "/") + ".pyx"], extra_compile_args=["-O3"])
                   for name in EXTENSIONS])

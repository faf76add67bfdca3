"""The package's compiled extensions (everything else is in pyproject.toml): the passes over a rig's
observations (drakehand.camera_kernels), the marker Jacobians' loops (drakehand.model.arm_hand)
and a piece of the end-to-end linearisation (drakehand.end_to_end.lm_solver)."""

from setuptools import Extension, setup

EXTENSIONS = ("drakehand._camera_kernel", "drakehand.model._kinematics_kernel", "drakehand.end_to_end._hessian_kernel")

setup(ext_modules=[Extension(name, [name.replace(".", "/") + ".pyx"], extra_compile_args=["-O3"])
                   for name in EXTENSIONS])

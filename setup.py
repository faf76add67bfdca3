"""The package's compiled extensions (everything else is in pyproject.toml): the passes over a rig's
observations (drakehand.camera_kernels), the marker Jacobians' loops (drakehand.model.arm_hand)
and two pieces of the end-to-end solver (drakehand.end_to_end.lm_solver: a piece of the
linearisation, the block Cholesky recursion of its step, which calls SciPy's BLAS and LAPACK)."""

from setuptools import Extension, setup

EXTENSIONS = ("drakehand._camera_kernel", "drakehand.model._kinematics_kernel", "drakehand.end_to_end._hessian_kernel",
              "drakehand.end_to_end._block_cholesky")

setup(ext_modules=[Extension(name, [name.replace(".", "/") + ".pyx"], extra_compile_args=["-O3"])
                   for name in EXTENSIONS])

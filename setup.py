"""The package's compiled extensions (everything else is in pyproject.toml): the passes over a rig's
observations (drakehand.camera_kernels), the marker Jacobians' loops (drakehand.model.arm_hand),
the per-frame elimination of the two-stage least squares (drakehand.two_stage.block_least_squares)
and two pieces of the end-to-end solver (drakehand.end_to_end.lm_solver: a piece of the
linearisation, the block Cholesky recursion of its step, which calls SciPy's BLAS and LAPACK)."""

from setuptools import Extension, setup

EXTENSIONS = ("drakehand._camera_kernel", "drakehand.model._kinematics_kernel", "drakehand.end_to_end._hessian_kernel",
              "drakehand.end_to_end._block_cholesky", "drakehand.two_stage._schur_kernel")

setup(ext_modules=[Extension(name, [name.replace(".", "/") + ".pyx"], extra_compile_args=["-O3"])
                   for name in EXTENSIONS])

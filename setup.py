"""The package's one compiled extension (everything else is in pyproject.toml): the reprojection
term's pass, drakehand.end_to_end.reprojection_kernels."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("drakehand.end_to_end._reprojection_kernel",
                             ["drakehand/end_to_end/_reprojection_kernel.pyx"], extra_compile_args=["-O3"])])

"""Studies: a manifest of participants and recordings, the runner that reconstructs them with both
methods (cached, resumable), metrics, mixed-effects statistics and the report.

- :mod:`drakehand.study.manifest`: the manifest;  :mod:`drakehand.study.methods_config`: the
  methods TOML;  :mod:`drakehand.study.runner`: :func:`run_study`;
- :mod:`drakehand.study.inputs`: inputs, cached results and ground truth read back;
- :mod:`drakehand.study.metrics`, :mod:`drakehand.study.stats`, :mod:`drakehand.study.report`.
"""

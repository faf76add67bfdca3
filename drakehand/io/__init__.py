"""Files in and out: calibrations, keypoint files and keypoint maps, reconstruction outputs, and
the strict TOML reading and atomic writing every reader and writer uses.

- :mod:`drakehand.io.calibration`: anipose / Pose2Sim calibration TOML;
- :mod:`drakehand.io.keypoint_files`: OpenPose, MMPose, ``.npz`` and CSV keypoint files;
- :mod:`drakehand.io.keypoint_maps`: input conventions onto model markers;
- :mod:`drakehand.io.results_files`: angles (CSV, ``.mot``), markers (``.trc``), JSON;
- :mod:`drakehand.io.strict_toml`, :mod:`drakehand.io.atomic_files`,
  :mod:`drakehand.io.natural_order`: the shared mechanics.
"""

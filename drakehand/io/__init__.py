"""Files in and out: calibrations, keypoint files, the shipped keypoint maps, reconstruction
outputs. ``io`` sits above ``model`` (it reads into and writes from the model's types) and below
the methods; the mechanics it uses (strict TOML, atomic files, locations, natural order, the
keypoint-map type) are in :mod:`drakehand.base`.

- :mod:`drakehand.io.calibration`: anipose / Pose2Sim calibration TOML;
- :mod:`drakehand.io.keypoint_files`: OpenPose, MMPose, ``.npz`` and CSV keypoint files;
- :mod:`drakehand.io.keypoint_maps`: the shipped input conventions onto model markers, by name;
- :mod:`drakehand.io.results_files`: angles (CSV, ``.mot``), markers (``.trc``), JSON;
- :mod:`drakehand.io.remote_folders`: a results folder at a URL, worked on through a local mirror.
"""

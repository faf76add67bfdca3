"""The shared mechanics every layer above stands on; it imports nothing else of drakehand.

- :mod:`drakehand.base.strict_toml`: TOML read strictly (unknown keys, wrong types refused);
- :mod:`drakehand.base.atomic_files`: files written whole or not at all;
- :mod:`drakehand.base.locations`: paths and URLs, and their content keys;
- :mod:`drakehand.base.natural_order`: ``cam_2`` before ``cam_10``;
- :mod:`drakehand.base.keypoint_maps`: the keypoint-map type (the shipped maps are loaded by
  :mod:`drakehand.io.keypoint_maps`);
- :mod:`drakehand.base.forked_map`: a function over groups in forked worker processes;
- :mod:`drakehand.base.folder_lock`: one run per results folder (local or at a URL);
- :mod:`drakehand.base.ctrl_c`: Ctrl-C deferred while modules load.
"""

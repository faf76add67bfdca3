"""Where the data files shipped inside the package are: the model's parameter table, its
SDFormat and OpenSim renderings and the keypoint maps, all under ``drakehand/model/data/``.

This module is the one place that knows it. The files are found with ``importlib.resources``, so
they resolve the same way in a checkout, an editable install and an installed wheel.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal, get_args

from drakehand.base.options import check_choice

PARAMETER_TABLE = "arm_hand_parameters.toml"
ModelVariant = Literal["right", "left", "both"]
MODEL_VARIANTS = get_args(ModelVariant)


def data_dir() -> Path:
    """The folder of the shipped data files.

    Raises:
        RuntimeError: if the package is not installed as files on disk (e.g. inside a zip
            archive): Drake's parser needs real paths.
    """
    root = resources.files("drakehand.model") / "data"
    if not isinstance(root, Path) or not root.is_dir():
        raise RuntimeError(f"drakehand's data files are not a folder on disk ({root}); install "
                           "drakehand with pip (unzipped), not from a zip archive")
    return root


def parameter_table_path() -> Path:
    """``arm_hand_parameters.toml``: the readable source of the model."""
    return data_dir() / PARAMETER_TABLE


def sdf_path(variant: ModelVariant) -> Path:
    """The generated SDFormat file of a model variant ("right", "left" or "both" arms)."""
    check_choice("variant", variant, ModelVariant)
    return data_dir() / f"arm_hand_{variant}.sdf"


def osim_path(variant: ModelVariant) -> Path:
    """The generated OpenSim model (``.osim``) of a model variant ("right", "left" or "both")."""
    return sdf_path(variant).with_suffix(".osim")


def keypoint_maps_dir() -> Path:
    """The folder of the shipped keypoint maps, ``<convention>.toml`` each."""
    return data_dir() / "keypoint_maps"

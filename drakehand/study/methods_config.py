"""Method configuration files: TOML sections loaded strictly into the typed option dataclasses.

Defaults live in the dataclasses only (``TwoStageConfig``, ``EndToEndConfig`` and their sections);
a file sets what it changes. Unknown keys and wrong types are errors naming the file and field::

    [two_stage.triangulation]
    reprojection_threshold_px = 12.0

    [two_stage.ik]
    solver = "snopt"
    lock_thorax_after_frames = 10

    [end_to_end]
    smoothness_weight = 50.0
    offset_prior_weight_px2_per_m2 = 30.0
    refine_cameras = true              # cameras refined in the fit (drakehand.end_to_end.camera_refinement)
    sync = "auto"                      # each camera's time offset estimated
    [end_to_end.loss]
    kind = "cauchy"
    scale_px = 8.0
    [end_to_end.priors]                # the participant priors (drakehand.model.priors)
    ratio_sd = { "fingers/hand" = 0.05 }
    [end_to_end.camera_priors]         # with refine_cameras: how far the calibration may be off
    rotation_sd_deg = 1.0
    translation_sd_m = 0.01

    [health]                           # what "converged" requires (drakehand.health)
    max_median_reprojection = 0.03

A weight both methods keep has its objective's unit in its name (``offset_prior_weight_px2_per_m2``
in ``[end_to_end]``, ``offset_prior_weight_m2_per_m2`` in ``[two_stage.scaling]``); an option's
old name (:data:`RENAMED`) is refused with its new one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from drakehand.base.strict_toml import TableReader, dataclass_from_table, load_toml
from drakehand.end_to_end import EndToEndConfig
from drakehand.health import HealthConfig
from drakehand.two_stage import TwoStageConfig

#: (section, old name) -> the new name (``[section] key`` where it moved to another section).
RENAMED = {
    ("end_to_end", "offset_prior_weight"): "offset_prior_weight_px2_per_m2",
    ("end_to_end", "scale_prior_weight"): "scale_prior_weight_px2",
    ("end_to_end", "ratio_priors"): "[end_to_end.priors] ratio_sd",
    ("end_to_end", "prior_offset_sd_m"): "[end_to_end.priors] offset_sd_m",
    ("end_to_end", "prior_tip_across_sd_m"): "[end_to_end.priors] tip_across_sd_m",
    ("end_to_end", "prior_scale_sd"): "[end_to_end.priors] scale_sd",
    ("two_stage", "marker_spread_m"): "[two_stage.priors] offset_sd_m",
    ("two_stage", "tip_across_spread_m"): "[two_stage.priors] tip_across_sd_m",
    ("two_stage.scaling", "offset_prior_weight"): "offset_prior_weight_m2_per_m2",
    ("two_stage.scaling", "tip_across_prior_weight"): "tip_across_prior_weight_m2_per_m2",
    ("two_stage.scaling", "scale_prior_weight"): "scale_prior_weight_m2",
    ("two_stage.scaling", "ratio_priors"): "[two_stage.priors] ratio_sd",
}


@dataclass(frozen=True)
class MethodsConfig:
    """Both methods' options, and the health checks both pass before a result is "converged"."""

    two_stage: TwoStageConfig = field(default_factory=TwoStageConfig)
    end_to_end: EndToEndConfig = field(default_factory=EndToEndConfig)
    health: HealthConfig = field(default_factory=HealthConfig)


def load_methods_config(path: str | Path | None) -> MethodsConfig:
    """Read a methods TOML (``None``: all defaults)."""
    if path is None:
        return MethodsConfig()
    data = load_toml(path)
    refuse_renamed(data, str(path))
    return dataclass_from_table(MethodsConfig, TableReader(data, str(path)))


def refuse_renamed(data: dict, file: str) -> None:
    """Raise ValueError ``"file: [section] old was renamed new"`` for the first old name (:data:`RENAMED`)
    that a methods TOML's parsed ``data`` holds."""
    for (section, old), new in RENAMED.items():
        table = data
        for part in section.split("."):
            table = table.get(part) if isinstance(table, dict) else None
        if isinstance(table, dict) and old in table:
            raise ValueError(f"{file}: [{section}] {old} was renamed {new}")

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
    [end_to_end.loss]
    kind = "cauchy"
    scale_px = 8.0

    [health]                           # what "converged" requires (drakehand.health)
    max_median_reprojection = 0.03
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from drakehand.base.strict_toml import TableReader, dataclass_from_table, load_toml
from drakehand.end_to_end import EndToEndConfig
from drakehand.health import HealthConfig
from drakehand.two_stage import TwoStageConfig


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
    root = TableReader(load_toml(path), str(path))
    config = dataclass_from_table(MethodsConfig, root)
    return config

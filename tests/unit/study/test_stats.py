"""Mixed-effects models on synthetic tables with a known planted effect (or none)."""

import numpy as np
import pandas as pd
import pytest

from drakehand.study import stats


def difference_table(effect: float, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(6):
        offset = rng.normal(scale=2.0)  # participant random intercept
        for rec in range(8):
            for joint in ("mcp2_flex", "pip2_flex", "dip2_flex", "pro_sup"):
                planted = effect if joint == "dip2_flex" else 0.0
                rows.append(dict(participant=f"P{p}", recording=f"r{rec}", joint=joint, unit="deg",
                                 abs_diff=10 + offset + planted + rng.normal(scale=3.0)))
            # a translation (m) is not an angle: it must not enter the model
            rows.append(dict(participant=f"P{p}", recording=f"r{rec}", joint="thorax_tx", unit="m",
                             abs_diff=1e3))
    return pd.DataFrame(rows)


def test_joint_effect_is_found():
    result = stats.joint_difference_model(difference_table(effect=8.0, seed=0))
    assert result.test_p < 1e-6
    assert result.coefficients.loc["C(joint)[T.mcp2_flex]", "coef"] == pytest.approx(-8.0, abs=2.0)
    assert "largest at dip2_flex" in result.summary and result.n_groups == 6


def test_no_effect_is_mostly_not_significant():
    p_values = [stats.joint_difference_model(difference_table(effect=0.0, seed=s)).test_p
                for s in range(20)]
    assert np.mean(np.array(p_values) > 0.05) >= 0.8


def pck_rows(interaction: float, seed: int) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(6):
        offset = rng.normal(scale=3.0)
        for paradigm in ("posture", "object"):
            for rec in range(5):
                for method in ("end_to_end", "two_stage"):
                    drop = interaction if (paradigm == "object" and method == "two_stage") else 0.0
                    rows.append(dict(participant=f"P{p}", recording=f"{paradigm}{rec}", method=method,
                                     paradigm=paradigm, pck=85 + offset - drop + rng.normal(scale=2.0)))
    return pd.DataFrame(rows)


def test_method_by_paradigm_interaction():
    found = stats.pck_model(pck_rows(15.0, seed=1))
    assert found.test_p < 1e-6 and "interaction significant" in found.summary
    none = [stats.pck_model(pck_rows(0.0, seed=s)).test_p for s in range(20)]
    assert np.mean(np.array(none) > 0.05) >= 0.8


def test_extension_model_and_text():
    rng = np.random.default_rng(3)
    rows = []
    for p in range(6):
        for rec in range(2):
            for method, distal in (("two_stage", 29.0), ("end_to_end", 1.0)):
                for level, base in (("distal IP", distal), ("proximal IP", 3.0), ("MCP", 10.0)):
                    rows.append(dict(participant=f"P{p}", recording=f"r{rec}", method=method,
                                     level=level, joint=level, flexion=base + rng.normal(scale=2.0)))
    result = stats.extension_model(pd.DataFrame(rows))
    assert result.test_p < 1e-6
    assert "two_stage: " in result.summary and "distal IP 28" in result.summary
    assert "formula: flexion ~ C(method) * C(level)" in result.to_text()


def test_one_participant_is_a_clear_error():
    table = difference_table(3.0, 0)
    with pytest.raises(ValueError, match="needs at least 2 participants, got 1"):
        stats.joint_difference_model(table[table["participant"] == "P0"])

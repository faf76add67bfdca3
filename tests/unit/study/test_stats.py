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


def heteroscedastic_table(seed: int) -> pd.DataFrame:
    """Differences with a known per-row standard deviation (0.5-8 deg), planted joint effects."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in range(8):
        offset = rng.normal(scale=2.0)
        for rec in range(4):
            for joint, planted in (("mcp2_flex", 0.0), ("pip2_flex", 1.0), ("dip2_flex", 3.0)):
                sd = rng.uniform(0.5, 8.0)
                rows.append(dict(participant=f"P{p}", recording=f"r{rec}", joint=joint, unit="deg",
                                 abs_diff=5 + offset + planted + rng.normal(scale=sd), abs_diff_sd=sd))
    return pd.DataFrame(rows)


def test_equal_precisions_give_the_unweighted_model():
    table = heteroscedastic_table(0).assign(abs_diff_sd=2.5)
    plain = stats.joint_difference_model(table)
    weighted = stats.joint_difference_model(table, weighted=True)
    np.testing.assert_allclose(weighted.coefficients[["coef", "se"]], plain.coefficients[["coef", "se"]],
                               rtol=1e-3, atol=1e-4)
    assert "weighted by precision" in weighted.name


def test_the_weighted_model_is_generalised_least_squares_at_its_variances():
    """At the fitted variance components (participant tau^2, residual sigma^2 / w_i), the fixed
    effects are the GLS estimate with V_p = tau^2 1 1^T + sigma^2 diag(1 / w) per participant, with
    the covariance (X^T V^-1 X)^-1; the planted effects (1 and 3 deg) are closer than unweighted."""
    table = heteroscedastic_table(1)
    weights = 1.0 / table["abs_diff_sd"].to_numpy() ** 2
    fit = stats.weighted_mixed_model("abs_diff ~ C(joint)", table, weights).fit(reml=True)
    tau2, sigma2 = float(fit.cov_re.iloc[0, 0]), float(fit.scale)
    X = np.c_[np.ones(len(table)), table["joint"].eq("mcp2_flex"), table["joint"].eq("pip2_flex")]
    y = table["abs_diff"].to_numpy()
    A, b = np.zeros((3, 3)), np.zeros(3)
    for p in table["participant"].unique():
        rows = (table["participant"] == p).to_numpy()
        V = tau2 * np.ones((rows.sum(), rows.sum())) + sigma2 * np.diag(1.0 / weights[rows])
        A += X[rows].T @ np.linalg.solve(V, X[rows])
        b += X[rows].T @ np.linalg.solve(V, y[rows])
    np.testing.assert_allclose(fit.fe_params.to_numpy(), np.linalg.solve(A, b), rtol=1e-6)
    # statsmodels inverts the observed information of every parameter, the variance components
    # included: the fixed effects' block is (X^T V^-1 X)^-1 to about 1 %
    np.testing.assert_allclose(np.asarray(fit.cov_params())[:3, :3], np.linalg.inv(A), rtol=0.02)
    weighted = stats.joint_difference_model(table, weighted=True).coefficients["coef"]
    plain = stats.joint_difference_model(table).coefficients["coef"]
    truth = {"C(joint)[T.mcp2_flex]": -3.0, "C(joint)[T.pip2_flex]": -2.0}
    assert sum(abs(weighted[k] - v) for k, v in truth.items()) < sum(abs(plain[k] - v) for k, v in truth.items())


def test_weighting_without_standard_deviations_is_a_clear_error():
    with pytest.raises(ValueError, match="needs the standard deviations \\('abs_diff_sd'\\)"):
        stats.joint_difference_model(difference_table(3.0, 0), weighted=True)

"""Linear mixed-effects models of the reference study (statsmodels ``MixedLM``, random intercept per
participant), each returned as a coefficient table and a plain-language summary line.

- :func:`joint_difference_model`: abs_diff ~ joint (which joints differ most between methods);
- :func:`extension_model`: flexion ~ method * level for the held ASL-B posture;
- :func:`pck_model`: pck ~ method * paradigm (does one method lose PCK on object tasks).

The first two can weight each observation by its precision (the fits' standard deviations):
:func:`weighted_mixed_model`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class MixedModelResult:
    """Attributes:
        name: which analysis.   formula: the fixed effects (statsmodels formula).
        coefficients: index term; columns coef, se, z, p, ci_low, ci_high.
        n_obs, n_groups: observations and participants.
        converged: statsmodels' convergence flag.
        test_term, test_p: the omnibus Wald test of the analysis' key term and its p-value.
        summary: one plain-language line.
    """

    name: str
    formula: str
    coefficients: pd.DataFrame
    n_obs: int
    n_groups: int
    converged: bool
    test_term: str
    test_p: float
    summary: str

    def to_text(self) -> str:
        return (f"{self.name}\nformula: {self.formula} + (1 | participant)\n"
                f"n = {self.n_obs} observations, {self.n_groups} participants, "
                f"converged = {self.converged}\n{self.coefficients.to_string(float_format='%.4g')}\n"
                f"{self.test_term}: p = {self.test_p:.3g}\n{self.summary}\n")


def _fit(name: str, data: pd.DataFrame, formula: str, test_prefix: str, describe,
         sd_column: str | None = None) -> MixedModelResult:
    """The random-intercept model of ``formula`` on ``data``; with ``sd_column``, each observation
    weighted by its precision 1 / sd^2 (``weighted_mixed_model``)."""
    if data["participant"].nunique() < 2:
        raise ValueError(f"{name}: a random intercept per participant needs at least 2 participants, "
                         f"got {data['participant'].nunique()}")
    if sd_column is None:
        import statsmodels.formula.api as smf  # the "stats" extra
        model = smf.mixedlm(formula, data, groups=data["participant"])
    else:
        model = weighted_mixed_model(formula, data, 1.0 / data[sd_column].to_numpy(float) ** 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # boundary / convergence warnings are reported below
        fit = model.fit(reml=True, method=["bfgs", "powell"])
    params = fit.fe_params
    ci = fit.conf_int().loc[params.index]
    coefficients = pd.DataFrame({"coef": params, "se": fit.bse_fe, "z": params / fit.bse_fe,
                                 "p": fit.pvalues.loc[params.index], "ci_low": ci[0], "ci_high": ci[1]})
    terms = [t for t in params.index if _matches(t, test_prefix)]
    if terms:  # Wald chi-square test that every coefficient of the term is zero
        from scipy.stats import chi2

        beta = params.loc[terms].to_numpy()
        covariance = fit.cov_params().loc[terms, terms].to_numpy()
        statistic = float(beta @ np.linalg.solve(covariance, beta))
        p_value = float(chi2.sf(statistic, len(terms)))
    else:
        p_value = np.nan
    return MixedModelResult(name=name, formula=formula, coefficients=coefficients, n_obs=int(fit.nobs),
                            n_groups=int(data["participant"].nunique()), converged=bool(fit.converged),
                            test_term=test_prefix, test_p=p_value,
                            summary=describe(coefficients, p_value))


def weighted_mixed_model(formula: str, data: pd.DataFrame, weights: np.ndarray):
    """A statsmodels ``MixedLM`` (random intercept per participant) whose residual variance is
    sigma^2 / w_i for observation i (``weights`` (n,) relative precisions, > 0): lme4's ``weights``,
    which ``MixedLM`` does not take. Multiplying row i by sqrt(w_i) makes the residuals
    homoscedastic and turns the participant's intercept into a random coefficient on sqrt(w_i),
    a model ``MixedLM`` fits exactly (``exog_re``); REML differs from the weighted model's by a
    constant, so estimates and standard errors are the weighted model's."""
    import statsmodels.api as sm  # the "stats" extra
    import statsmodels.formula.api as smf

    weights = np.asarray(weights, float)
    if weights.shape != (len(data),) or not (np.isfinite(weights) & (weights > 0)).all():
        raise ValueError(f"weights: expected {len(data)} finite positive precisions")
    unweighted = smf.mixedlm(formula, data, groups=data["participant"])  # the design, from the formula
    root = np.sqrt(weights)
    X = pd.DataFrame(unweighted.exog * root[:, None], columns=unweighted.exog_names, index=data.index)
    y = pd.Series(unweighted.endog * root, index=data.index, name=unweighted.endog_names)
    return sm.MixedLM(y, X, groups=data["participant"].to_numpy(), exog_re=root[:, None])


def _matches(term: str, prefix: str) -> bool:
    """Whether a coefficient name belongs to a term: 'C(joint)' matches 'C(joint)[T.x]'; an
    interaction 'a:b' matches coefficients with both factors and one ':'."""
    if ":" in prefix:
        parts = prefix.split(":")
        pieces = term.split(":")
        return len(pieces) == len(parts) and all(p.startswith(q) for p, q in zip(pieces, parts))
    return term.startswith(prefix) and ":" not in term


def _significance(p: float) -> str:
    if not np.isfinite(p):
        return "could not be tested"
    return f"significant (p = {p:.2g})" if p < 0.05 else f"not significant (p = {p:.2g})"


def _with_precision(data: pd.DataFrame, value: str, sd: str, weighted: bool) -> pd.DataFrame:
    """``data``'s rows with a finite ``value`` and, when ``weighted``, a finite positive ``sd``."""
    data = data.dropna(subset=[value])
    if not weighted:
        return data
    if sd not in data:
        raise ValueError(f"weighting by precision needs the standard deviations ('{sd}'): the fits have none")
    return data[np.isfinite(data[sd]) & (data[sd] > 0)]


def joint_difference_model(differences: pd.DataFrame, *, weighted: bool = False) -> MixedModelResult:
    """abs_diff ~ C(joint) + (1 | participant) on :func:`drakehand.metrics.angle_differences`
    rows (rotational joints only, held coordinates left out); ``weighted``: each row by the
    precision of its difference (``abs_diff_sd``)."""
    measured = differences["unit"] == "deg"
    if "held" in differences:
        measured &= ~differences["held"].astype(bool)
    data = _with_precision(differences[measured], "abs_diff", "abs_diff_sd", weighted)
    overall = data["abs_diff"].mean()
    spread = data["abs_diff"].std()

    def describe(coefficients, p):
        by_joint = data.groupby("joint")["abs_diff"].mean().sort_values()
        return (f"Methods differ by {overall:.1f}° ± {spread:.1f}° on average; the joint effect is "
                f"{_significance(p)}; largest at {by_joint.index[-1]} ({by_joint.iloc[-1]:.1f}°), "
                f"smallest at {by_joint.index[0]} ({by_joint.iloc[0]:.1f}°).")

    return _fit("joint differences between methods" + " (weighted by precision)" * weighted, data,
                "abs_diff ~ C(joint)", "C(joint)", describe, "abs_diff_sd" if weighted else None)


def extension_model(extension: pd.DataFrame, *, weighted: bool = False) -> MixedModelResult:
    """flexion ~ C(method) * C(level) + (1 | participant) on
    :func:`drakehand.metrics.extension_table` rows (two methods); ``weighted``: each row by the
    precision of its mean flexion (``flexion_sd``)."""
    data = _with_precision(extension, "flexion", "flexion_sd", weighted).copy()

    def describe(coefficients, p):
        means = data.groupby(["method", "level"])["flexion"].mean().unstack()
        parts = [f"{m}: " + ", ".join(f"{lvl} {means.loc[m, lvl]:.1f}°" for lvl in means.columns)
                 for m in means.index]
        return (f"Deviation from full extension in the held posture — {'; '.join(parts)}; "
                f"method x level interaction {_significance(p)}.")

    return _fit("ASL-B extension by method and joint level" + " (weighted by precision)" * weighted, data,
                "flexion ~ C(method) * C(level)", "C(method):C(level)", describe,
                "flexion_sd" if weighted else None)


def pck_model(pck: pd.DataFrame) -> MixedModelResult:
    """pck ~ C(method) * C(paradigm) + (1 | participant) on per-recording PCK rows
    (columns recording, method, participant, paradigm, pck)."""
    data = pck.dropna(subset=["pck"]).copy()

    def describe(coefficients, p):
        means = data.groupby(["method", "paradigm"])["pck"].mean().unstack()
        parts = [f"{m}: " + ", ".join(f"{par} {means.loc[m, par]:.1f} %" for par in means.columns)
                 for m in means.index]
        return f"PCK — {'; '.join(parts)}; method x paradigm interaction {_significance(p)}."

    return _fit("PCK by method and task paradigm", data, "pck ~ C(method) * C(paradigm)",
                "C(method):C(paradigm)", describe)

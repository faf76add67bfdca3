"""The study report: metric tables (CSV + Parquet), mixed-effects statistics (CSV + text), figures
(PNG) and one HTML page that puts them together with the convergence table. Written atomically.

Figures, after the reference study: the per-joint difference map between methods (its Fig. 3),
joint-angle traces of the held ASL-B posture with mean ± s.d. across trials (Fig. 4B), PCK by task
and method (Fig. 6), and, when the study has ground truth, the error of each method per joint.
"""

from __future__ import annotations

import functools
import html
import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pandas as pd

from drakehand.base.atomic_files import atomic_write, atomic_write_bytes, atomic_write_text
from drakehand.base.locations import is_url
from drakehand.io.remote_folders import mirror
from drakehand.model import ArmHandModel, load_model
from drakehand.study import metrics, stats
from drakehand.study.inputs import METHODS, load_result
from drakehand.study.manifest import StudyManifest
from drakehand.study.participant_tables import TABLES, combined, participant_tables

COLORS = {"end_to_end": "#1f77b4", "two_stage": "#ff7f0e"}
LABELS = {"end_to_end": "end-to-end", "two_stage": "two-stage"}


def compute_tables(manifest: StudyManifest, out: Path, status: dict | None = None,
                   problems: list | None = None) -> dict[str, pd.DataFrame]:
    """Every metric table of a study run, from whatever subset of results finished: each
    participant's saved tables (``drakehand.study.participant_tables``; computed now where missing
    or stale), combined one participant at a time. What could not be used is appended to
    ``problems`` as (participant, what, reason); the convergence table has a row for every
    recording and method of the manifest, "failed" with the reason where no result exists."""
    problems = [] if problems is None else problems
    entries = {e.name: e for e in manifest.recordings}
    tables: dict[str, list] = {name: [] for name in TABLES}
    for participant in manifest.participants:
        try:
            saved, found = participant_tables(manifest, out, participant)
        except (ValueError, OSError) as error:
            problems.append((participant, "tables", str(error)))
            continue
        problems += found
        for name, table in saved.items():
            if not table.empty:
                tables[name].append(table)
    out_tables = combined(tables)
    out_tables["convergence"] = _convergence(manifest, out_tables["convergence"], status or {})
    out_tables["coverage"] = metrics.coverage_by_group(out_tables["errors_vs_truth"])
    for key in ("pck", "reprojection", "differences", "errors_vs_truth", "extension", "convergence"):
        table = out_tables[key]
        if not table.empty and "recording" in table:
            table["task"] = table["recording"].map(lambda n: entries[n].task if n in entries else "")
            table["paradigm"] = table["recording"].map(lambda n: entries[n].paradigm if n in entries else "")
    return out_tables


def _convergence(manifest: StudyManifest, table: pd.DataFrame, status: dict) -> pd.DataFrame:
    """A row for every recording and method: the result's status (``table``: the rows of the
    results that exist), or "failed" and why not."""
    have = set(zip(table["recording"], table["method"])) if not table.empty else set()
    rows = []
    for participant in manifest.participants:
        info = status.get("participants", {}).get(participant, {})
        unread = {f["recording"]: f["reason"] for f in info.get("failures", [])}
        for entry in manifest.recordings_of(participant):
            for method in METHODS:
                if (entry.name, method) in have:
                    continue
                state = info.get(method, {})
                reason = unread.get(entry.name) or state.get("reason") or (
                    "no result (not run yet, or its result file is damaged)")
                rows.append(dict(recording=entry.name, participant=participant, method=method,
                                 converged=False, status="failed", severity="failure", frames_ok=0.0,
                                 warnings="", message=reason))
    return pd.concat([table, pd.DataFrame(rows)], ignore_index=True) if rows else table


def compute_statistics(tables: dict[str, pd.DataFrame]) -> dict:
    """The three mixed-effects models where the tables allow them, the first two also with each
    observation weighted by its precision (the fits' standard deviations); a reason string
    otherwise."""
    out = {}
    pck = metrics.pck_per_recording(tables["pck"]) if not tables["pck"].empty else pd.DataFrame()
    if not pck.empty:
        paradigm = tables["pck"].drop_duplicates("recording").set_index("recording")["paradigm"]
        pck["paradigm"] = pck["recording"].map(paradigm)
    weighted = functools.partial(stats.joint_difference_model, weighted=True), functools.partial(
        stats.extension_model, weighted=True)
    for name, fun, table in (("joint_differences", stats.joint_difference_model, tables["differences"]),
                             ("joint_differences_by_precision", weighted[0], tables["differences"]),
                             ("asl_b_extension", stats.extension_model, tables["extension"]),
                             ("asl_b_extension_by_precision", weighted[1], tables["extension"]),
                             ("pck_paradigm", stats.pck_model, pck)):
        try:
            if table.empty:
                raise ValueError("no data for this analysis")
            out[name] = fun(table)
        except (ValueError, np.linalg.LinAlgError) as error:
            out[name] = f"not computed: {error}"
        except ImportError:
            out[name] = "not computed: statsmodels is not installed (pip install 'drakehand[stats]')"
    return out


def build_report(manifest: StudyManifest, out: str | Path, *, status: dict | None = None) -> Path | str:
    """Tables, statistics, figures and ``report.html`` under ``out`` from whatever results exist;
    the page says what did not finish and why. ``status``: the run's status document (default:
    ``<out>/status.json`` if present). Returns the HTML path (its URL for a results folder at a
    URL, built in a local mirror of the participants' tables and results:
    ``drakehand.io.remote_folders``)."""
    if is_url(str(out)):
        with mirror(str(out), ["status.json", "*/tables.json", "*/*/reconstruction.json"]) as local:
            page = build_report(manifest, local.path, status=status)
            return f"{local.url}/{Path(page).relative_to(local.path).as_posix()}"
    out = Path(out)
    model = load_model(manifest.side)
    if status is None:
        try:
            status = json.loads((out / "status.json").read_text())
        except (OSError, ValueError):
            status = {}
    problems: list = []
    tables = compute_tables(manifest, out, status, problems)
    for name, table in tables.items():
        atomic_write_text(out / "tables" / f"{name}.csv", table.to_csv(index=False))
        _write_parquet(table, out / "tables" / f"{name}.parquet")
    statistics = compute_statistics(tables)
    for name, result in statistics.items():
        if isinstance(result, str):
            atomic_write_text(out / "stats" / f"{name}.txt", result + "\n")
        else:
            atomic_write_text(out / "stats" / f"{name}.txt", result.to_text())
            atomic_write_text(out / "stats" / f"{name}.csv", result.coefficients.to_csv())
    figures = make_figures(model, manifest, out, tables)
    return write_html(manifest, out, tables, statistics, figures, problems)


def _write_parquet(table: pd.DataFrame, path: Path) -> None:
    try:
        import pyarrow  # noqa: F401  (pandas needs it for Parquet)
    except ImportError:  # the report extra is not installed: CSV only
        return
    atomic_write(path, lambda p: table.to_parquet(p, index=False))


# -------------------------------------------------------------------------------------------------
def make_figures(model: ArmHandModel, manifest: StudyManifest, out: Path,
                 tables: dict[str, pd.DataFrame]) -> dict[str, Path]:
    """The report's PNG figures (drawn on ``matplotlib.figure.Figure`` objects: the process's
    plotting backend and pyplot state are left alone); none without matplotlib (the "report"
    extra)."""
    figures = {}
    if importlib.util.find_spec("matplotlib") is None:
        return figures
    for name, draw in (("difference_map", _difference_map), ("asl_b_traces", _asl_b_traces),
                       ("object_task_traces", _object_task_traces), ("pck_by_task", _pck_by_task),
                       ("error_vs_truth", _error_vs_truth), ("uncertainty_bands", _uncertainty_bands)):
        fig = draw(model, manifest, out, tables)
        if fig is not None:
            figures[name] = _save(fig, out / "figures" / f"{name}.png")
    return figures


def _figure(figsize):
    from matplotlib.figure import Figure
    return Figure(figsize=figsize)


def _save(fig, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return atomic_write_bytes(path, buffer.getvalue())


def _difference_map(model, manifest, out, tables):
    """Per-joint mean (disc) and mean + s.d. (ring) absolute difference between the methods: one
    row per digit (the model's digit groups), its joints proximal to distal."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    d = tables["differences"]
    if d.empty:
        return None
    stats_by_joint = d.groupby("joint")["abs_diff"].agg(["mean", "std"])
    digits = {g: model.coordinate_groups[g] for g in model.digit_groups}
    width = max(len(joints) for joints in digits.values())
    fig = _figure((1.5 * width + 1, 5))
    ax = fig.add_subplot()
    cmap = matplotlib.colormaps["viridis"]
    vmax = float(np.nanmax(stats_by_joint["mean"] + stats_by_joint["std"].fillna(0)))
    for y, joints in enumerate(digits.values()):
        for x, joint in enumerate(joints):
            if joint not in stats_by_joint.index:
                continue
            mean, sd = stats_by_joint.loc[joint, "mean"], np.nan_to_num(stats_by_joint.loc[joint, "std"])
            ax.scatter(x, y, s=40 * (mean + sd), facecolors="none", edgecolors=cmap((mean + sd) / vmax), lw=2)
            ax.scatter(x, y, s=40 * mean, color=cmap(mean / vmax))
            ax.annotate(f"{joint}\n{mean:.1f}°", (x, y), xytext=(0, -26), textcoords="offset points",
                        ha="center", fontsize=7)
    ax.set_xticks(range(width), [f"joint {k + 1}" for k in range(width)])
    ax.set_yticks(range(len(digits)), list(digits))
    ax.set_xlim(-0.6, width - 0.4)
    ax.set_ylim(-0.7, len(digits) - 0.5)
    ax.invert_yaxis()
    ax.set_title("Mean absolute difference between methods (disc: mean, ring: mean + s.d.)", fontsize=9)
    fig.colorbar(ScalarMappable(cmap=cmap, norm=Normalize(0, vmax)), ax=ax, label="degrees")
    return fig


# The reference study's Fig. 4B: middle, ring and little finger flexion through the ASL-B hold.
ASL_B_JOINTS = tuple(f"{level}{n}_flex" for n in (3, 4, 5) for level in ("mcp", "pip", "dip"))


def _asl_b_traces(model, manifest, out, tables):
    """Middle, ring and little finger joints through the held ASL-B posture, mean ± s.d."""
    trials = [e for e in manifest.recordings if e.task == "asl_b"]
    joints = [model.coordinate_name(model.sides[0], j) for j in ASL_B_JOINTS
              if j in model.coordinate_base_names]  # the side that forms the posture
    if not trials or not joints:
        return None
    fig = _figure((10, 7))
    axes = fig.subplots(3, 3, sharex=True)
    for method, by_name in _fits(manifest, out, trials).items():
        series = [by_name[e.name] for e in trials if e.name in by_name]
        if not series:
            continue
        n = min(s.n_frames for s in series)
        t = series[0].times[:n]
        for ax, joint in zip(axes.ravel(), joints):
            values = np.degrees(np.stack([s.coordinate(joint)[:n] for s in series]))
            for v in values:
                ax.plot(t, v, color=COLORS[method], alpha=0.2, lw=0.7)
            mean, sd = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            ax.plot(t, mean, color=COLORS[method], lw=2, ls="-" if method == "two_stage" else "--",
                    label=LABELS[method])
            ax.fill_between(t, mean - sd, mean + sd, color=COLORS[method], alpha=0.15)
            ax.set_title(joint, fontsize=9)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("flexion (deg)")
    fig.suptitle(f"ASL 'B' posture, {len(trials)} trials: mean ± s.d. across trials")
    fig.tight_layout()
    return fig


GROUPS = {  # the reference study's Fig. 5 averages
    "distal (DIP 2-5, thumb IP)": ("dip2_flex", "dip3_flex", "dip4_flex", "dip5_flex", "ip1_flex"),
    "proximal (PIP 2-5, thumb MCP)": ("pip2_flex", "pip3_flex", "pip4_flex", "pip5_flex", "mcp1_flex"),
    "base (MCP 2-5, thumb CMC)": ("mcp2_flex", "mcp3_flex", "mcp4_flex", "mcp5_flex", "cmc1_flex"),
}


def _object_task_traces(model, manifest, out, tables):
    """Group-averaged joint angles through an object task (ball if present), mean ± s.d., of the
    model's first side (the one that does a one-arm task)."""
    if not all(j in model.coordinate_base_names for joints in GROUPS.values() for j in joints):
        return None
    groups = {label: [model.coordinate_name(model.sides[0], j) for j in joints]
              for label, joints in GROUPS.items()}
    object_tasks = [e.task for e in manifest.recordings if e.paradigm == "object"]
    if not object_tasks:
        return None
    task = "grasp_ball" if "grasp_ball" in object_tasks else object_tasks[0]
    trials = [e for e in manifest.recordings if e.task == task]
    fig = _figure((8, 7))
    axes = fig.subplots(3, 1, sharex=True)
    drawn = False
    for method, by_name in _fits(manifest, out, trials).items():
        series = [by_name[e.name] for e in trials if e.name in by_name]
        if not series:
            continue
        n = min(s.n_frames for s in series)
        t = series[0].times[:n]
        for ax, (label, joints) in zip(axes, groups.items()):
            values = np.degrees(np.stack([np.mean([s.coordinate(j)[:n] for j in joints], axis=0)
                                          for s in series]))
            mean, sd = np.nanmean(values, axis=0), np.nanstd(values, axis=0)
            ax.plot(t, mean, color=COLORS[method], lw=2, ls="-" if method == "two_stage" else "--",
                    label=LABELS[method])
            ax.fill_between(t, mean - sd, mean + sd, color=COLORS[method], alpha=0.15)
            ax.set_title(label, fontsize=9)
            ax.set_ylabel("deg")
            drawn = True
    if not drawn:
        return None
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{task}: group-averaged joint angles, mean ± s.d. across {len(trials)} trials")
    fig.tight_layout()
    return fig


BAND_JOINTS = ("elbow_flexion", "mcp2_flex", "pip2_flex", "dip2_flex")


def _uncertainty_bands(model, manifest, out, tables):
    """One recording (the first object task's, else the first) through both methods, with each
    coordinate's 95 % interval per frame (+-1.96 standard deviations) where the fit has them."""
    joints = [model.coordinate_name(model.sides[0], j) for j in BAND_JOINTS if j in model.coordinate_base_names]
    entry, fits = _first_with_sd(manifest, out) if joints else (None, {})
    if entry is None:
        return None
    fig = _figure((10, 2.2 * len(joints)))
    axes = np.atleast_1d(fig.subplots(len(joints), 1, sharex=True))
    for method, fit in fits.items():
        for ax, joint in zip(axes, joints):
            i = model.coordinate_names.index(joint)
            value = np.degrees(np.where(fit.frame_ok, fit.coordinates[:, i], np.nan))
            ax.plot(fit.times, value, color=COLORS[method], lw=1.2, label=LABELS[method])
            if fit.coordinate_sd is not None:
                half = 1.96 * np.degrees(fit.coordinate_sd[:, i])
                ax.fill_between(fit.times, value - half, value + half, color=COLORS[method], alpha=0.2, lw=0)
            ax.set_title(joint, fontsize=9)
            ax.set_ylabel("deg")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{entry.name}: joint angles with their 95 % intervals")
    fig.tight_layout()
    return fig


def _first_with_sd(manifest: StudyManifest, out: Path):
    """(entry, {method: fit}) of the first object-task recording whose fits have standard
    deviations, else of the first other one; (None, {}) without any. Reads each participant's
    results at most once per paradigm kind."""
    for kind in (True, False):
        entries = [e for e in manifest.recordings if (e.paradigm == "object") == kind]
        for participant in dict.fromkeys(e.participant for e in entries):
            own = [e for e in entries if e.participant == participant]
            fits = _fits(manifest, out, own)
            for entry in own:
                chosen = {m: by[entry.name] for m, by in fits.items() if entry.name in by}
                if any(f.coordinate_sd is not None for f in chosen.values()):
                    return entry, chosen
    return None, {}


def _fits(manifest: StudyManifest, out: Path, entries) -> dict[str, dict]:
    """{method: {recording: RecordingFit}} of ``entries`` from the saved results, read one
    participant at a time: only these recordings' fits are kept, not the study's results."""
    wanted: dict[str, set] = {}
    for e in entries:
        wanted.setdefault(e.participant, set()).add(e.name)
    fits: dict[str, dict] = {m: {} for m in METHODS}
    for participant, names in wanted.items():
        for method in METHODS:
            result, _ = load_result(manifest, out, participant, method)
            if result is not None:
                fits[method].update({r.name: r for r in result.recordings if r.name in names})
    return fits


def _pck_by_task(model, manifest, out, tables):
    if tables["pck"].empty:
        return None
    pck = metrics.pck_per_recording(tables["pck"])
    task = tables["pck"].drop_duplicates("recording").set_index("recording")["task"]
    pck["task"] = pck["recording"].map(task)
    order = list(dict.fromkeys(e.task for e in manifest.recordings))
    fig = _figure((max(6, len(order) * 0.8), 4))
    ax = fig.add_subplot()
    for k, method in enumerate(("end_to_end", "two_stage")):
        rows = pck[pck["method"] == method]
        for i, name in enumerate(order):
            v = rows[rows["task"] == name]["pck"].dropna()
            x = i + (k - 0.5) * 0.3
            ax.scatter(np.full(len(v), x), v, color=COLORS[method], s=14, alpha=0.7,
                       label=LABELS[method] if i == 0 else None)
            if len(v):
                ax.hlines(v.mean(), x - 0.12, x + 0.12, color=COLORS[method], lw=2)
    ax.set_xticks(range(len(order)), order, rotation=45, ha="right")
    ax.set_ylabel("PCK @ 10 px (%)")
    ax.legend(fontsize=8)
    ax.set_title("Percentage of correct keypoints (confidence > 0.5) by task and method")
    return fig


def _error_vs_truth(model, manifest, out, tables):
    e = tables["errors_vs_truth"]
    if e.empty:
        return None
    e = e[(e["unit"] == "deg") & ~e["held"].astype(bool)]
    means = e.groupby(["joint", "method"])["mae"].mean().unstack()
    joints = [j for j in e["joint"].unique()]
    fig = _figure((12, 4))
    ax = fig.add_subplot()
    x = np.arange(len(joints))
    for k, method in enumerate(("end_to_end", "two_stage")):
        if method in means:
            ax.bar(x + (k - 0.5) * 0.4, means.loc[joints, method], width=0.4, color=COLORS[method],
                   label=LABELS[method])
    ax.set_xticks(x, joints, rotation=90)
    ax.set_ylabel("mean absolute error (deg)")
    ax.legend()
    ax.set_title("Error against ground truth per joint")
    return fig


# -------------------------------------------------------------------------------------------------
def write_html(manifest, out: Path, tables, statistics, figures, problems=()) -> Path:
    def table_html(df: pd.DataFrame, max_rows: int = 60) -> str:
        if df.empty:
            return "<p><em>no data</em></p>"
        return df.head(max_rows).to_html(index=False, float_format=lambda v: f"{v:.3g}", border=0,
                                         classes="t")

    parts = [f"<h1>{html.escape(manifest.name)}</h1>",
             f"<p>{len(manifest.recordings)} recordings, {len(manifest.participants)} participants; "
             f"manifest <code>{html.escape(str(manifest.path))}</code>.</p>"]
    conv = tables["convergence"]
    if not conv.empty:
        summary = conv.groupby("method")["converged"].agg(["sum", "count"])
        parts.append("<h2>Convergence</h2><p>" + "; ".join(
            f"{LABELS.get(m, m)}: {int(r['sum'])} of {int(r['count'])} recordings converged"
            for m, r in summary.iterrows()) + "</p>")
        unfinished = conv[conv["status"] != "converged"]
        if not unfinished.empty:
            parts.append("<h3>Not converged or not finished</h3>")
            parts.append(table_html(unfinished[["recording", "method", "status", "message"]], max_rows=500))
        warned = conv[conv["warnings"].fillna("").astype(str) != ""]
        if not warned.empty:
            parts.append("<h3>Plausibility warnings</h3><p>A scale at its bound, a joint at a limit in more "
                         "than a fifth of the frames, jumps between consecutive frames, or keypoints of the other "
                         "hand (wrong_side): the result is there, but check it.</p>")
            parts.append(table_html(warned[["recording", "method", "status", "warnings"]], max_rows=500))
        parts.append(table_html(conv))
    if problems:
        parts.append("<h3>Inputs left out of the tables</h3><ul>" + "".join(
            f"<li>{html.escape(str(p))} / {html.escape(str(w))}: {html.escape(str(r))}</li>"
            for p, w, r in problems) + "</ul>")
    parts.append("<h2>Statistics</h2>")
    for name, result in statistics.items():
        if isinstance(result, str):
            parts.append(f"<p><b>{name}</b>: {html.escape(result)}</p>")
        else:
            parts.append(f"<h3>{html.escape(result.name)}</h3><p>{html.escape(result.summary)}</p>")
            parts.append(result.coefficients.to_html(float_format=lambda v: f"{v:.3g}", border=0, classes="t"))
    parts.append("<h2>Figures</h2>")
    if not figures:
        parts.append("<p><em>No figures: they need matplotlib (pip install 'drakehand[report]').</em></p>"
                     if importlib.util.find_spec("matplotlib") is None else "<p><em>no data</em></p>")
    for name, path in figures.items():
        parts.append(f'<figure><img src="{path.relative_to(out).as_posix()}" alt="{name}">'
                     f"<figcaption>{name.replace('_', ' ')}</figcaption></figure>")
    for key, title in (("errors_vs_truth", "Error against ground truth"),
                       ("coverage", "How often the 95 % intervals contain the true angle"),
                       ("reprojection", "Reprojection error"), ("extension", "ASL-B extension")):
        if not tables[key].empty:
            parts.append(f"<h2>{title}</h2>")
            df = tables[key]
            if key == "errors_vs_truth":
                df = df.groupby(["method", "joint"], as_index=False)[
                    [c for c in ("mae", "rmse", "median_sd", "coverage_95") if c in df]].mean()
            parts.append(table_html(df))
    parts.append("<p>Tables (CSV, Parquet) in <code>tables/</code>, statistics in <code>stats/</code>.</p>")
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>drakehand report</title>"
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
            "table.t{border-collapse:collapse;font-size:12px}table.t td,table.t th{padding:2px 6px;"
            "border-bottom:1px solid #ddd}img{max-width:100%}</style></head><body>"
            + "\n".join(parts) + "</body></html>")
    return atomic_write_text(out / "report.html", page)

"""One participant's metric tables, computed where its results are and saved beside them: a task of
the study's graph after the participant's two methods, so that the report combines small tables
instead of reading every result of the study into one process.

Saved as ``<out>/<participant>/tables.json``: each table's columns, dtypes and values (floats
written exactly), the problems met while computing them, and the digest of everything they were
computed from (the participant's inputs and ground truth, both methods' result files, the package
version): tables whose digest no longer matches are computed again, never reused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from drakehand.base.atomic_files import atomic_write_text
from drakehand.base.locations import content_key
from drakehand.io.results_files import results_salt
from drakehand.study import metrics
from drakehand.study.inputs import METHODS, load_inputs, load_result, load_truth, read_arrays, result_path
from drakehand.study.manifest import StudyManifest

TABLES = ("pck", "reprojection", "differences", "errors_vs_truth", "extension", "limit_proximity",
          "smoothness", "scale_errors", "convergence")
FORMAT = "drakehand.participant_tables/1"

Problem = tuple[str, str, str]  # (participant, what, reason)


def tables_path(out: str | Path, participant: str) -> Path:
    """Where a participant's tables are saved."""
    return Path(out) / participant / "tables.json"


def tables_digest(manifest: StudyManifest, out: str | Path, participant: str) -> str:
    """Identifies what a participant's tables depend on: ``StudyManifest.digest``, the content of
    its ground-truth files and of both methods' result files (a missing one counts as missing),
    and the package version and schemas."""
    h = hashlib.sha256(f"{FORMAT}:{manifest.digest(participant, salt=results_salt())}".encode())
    truth = [e.truth for e in manifest.recordings_of(participant) if e.truth is not None]
    truth += [manifest.participant_truth[participant]] if participant in manifest.participant_truth else []
    for path in truth + [result_path(out, participant, m) for m in METHODS]:
        h.update(str(path.name).encode())
        h.update(content_key(path))
    return h.hexdigest()[:16]


def participant_tables(manifest: StudyManifest, out: str | Path, participant: str
                       ) -> tuple[dict[str, pd.DataFrame], list[Problem]]:
    """The participant's tables and problems: the saved ones where their digest matches, else
    computed now and saved. Every path returns them as read back from the file, so a table is the
    same whichever process computed it."""
    path = tables_path(out, participant)
    digest = tables_digest(manifest, out, participant)
    saved = _read(path, digest)
    if saved is None:
        write_participant_tables(manifest, out, participant, digest=digest)
        saved = _read(path, digest)
    if saved is None:
        raise ValueError(f"{path}: written but not readable back")
    return saved


def write_participant_tables(manifest: StudyManifest, out: str | Path, participant: str, *,
                             digest: str | None = None) -> Path:
    """Compute the participant's tables from its saved results and save them (atomically)."""
    digest = digest or tables_digest(manifest, out, participant)
    tables, problems = compute_participant_tables(manifest, out, participant)
    document = {"format": FORMAT, "participant": participant, "digest": digest,
                "problems": [list(p) for p in problems],
                "tables": {name: _encode(table) for name, table in tables.items()}}
    return atomic_write_text(tables_path(out, participant), json.dumps(document))


def compute_participant_tables(manifest: StudyManifest, out: str | Path, participant: str
                               ) -> tuple[dict[str, pd.DataFrame], list[Problem]]:
    """Every metric table (``TABLES``) of one participant from its saved results, whichever of the
    two methods finished; the convergence table has rows for the results that exist (the study's
    status adds the missing ones). What could not be used is returned as problems."""
    tables: dict[str, list] = {name: [] for name in TABLES}
    problems: list[Problem] = []
    available = {m: r for m in METHODS if (r := load_result(manifest, out, participant, m)[0]) is not None}
    if not available:
        return combined(tables), problems
    tables["convergence"].append(metrics.convergence_table(list(available.values())))
    failures: list = []
    try:
        rig, model, keypoints = load_inputs(manifest, participant, failures)
    except (ValueError, OSError) as error:
        return combined(tables), [(participant, "inputs", str(error))]
    problems += [(participant, f["recording"], f["reason"]) for f in failures]
    entries = {e.name: e for e in manifest.recordings_of(participant)}
    truth = {}
    for name in keypoints:
        try:
            truth[name] = load_truth(entries[name])
        except ValueError as error:
            problems.append((participant, name, str(error)))
    hold = {n: t["posture_hold"] for n, t in truth.items() if t is not None and "posture_hold" in t}
    tasks = {n: entries[n].task for n in keypoints}
    coordinates = {n: t["coordinates"] for n, t in truth.items() if t is not None}
    true_scales = _true_scales(manifest, participant, problems)
    available = {m: replace(r, recordings=tuple(f for f in r.recordings if f.name in keypoints))
                 for m, r in available.items()}
    for result in available.values():
        tables["pck"].append(metrics.pck_table(model, rig, result, keypoints))
        tables["reprojection"].append(metrics.reprojection_table(model, rig, result, keypoints))
        tables["extension"].append(metrics.extension_table(result, hold, tasks, model=model))
        tables["limit_proximity"].append(metrics.limit_proximity_table(model, result))
        tables["smoothness"].append(metrics.smoothness_table(model, result))
        if coordinates:
            tables["errors_vs_truth"].append(metrics.errors_against_truth(model, result, coordinates))
        if true_scales is not None:
            tables["scale_errors"].append(metrics.scale_errors(result, true_scales))
    if len(available) == 2:
        tables["differences"].append(metrics.angle_differences(model, available["end_to_end"],
                                                               available["two_stage"]))
    return combined(tables), problems


def _true_scales(manifest: StudyManifest, participant: str, problems: list) -> np.ndarray | None:
    path = manifest.participant_truth.get(participant)
    if path is None:
        return None
    try:
        return read_arrays(path)["scales"]
    except (OSError, ValueError, KeyError) as error:
        problems.append((participant, "truth", f"{path}: {error}"))
        return None


def combined(tables: dict[str, list]) -> dict[str, pd.DataFrame]:
    """Each table's parts concatenated (an empty table for none)."""
    return {k: pd.concat(v, ignore_index=True) if v else pd.DataFrame() for k, v in tables.items()}


def _encode(table: pd.DataFrame) -> dict:
    """Columns, dtypes and values; floats as Python floats, whose JSON text reads back exactly."""
    return {"columns": [str(c) for c in table.columns],
            "dtypes": [str(t) for t in table.dtypes],
            "values": [table[c].tolist() for c in table.columns]}


def _decode(encoded: dict) -> pd.DataFrame:
    columns = encoded["columns"]
    if not columns:
        return pd.DataFrame()
    table = pd.DataFrame(dict(zip(columns, encoded["values"], strict=True)), columns=columns)
    return table.astype(dict(zip(columns, encoded["dtypes"], strict=True)))


def _read(path: Path, digest: str) -> tuple[dict[str, pd.DataFrame], list[Problem]] | None:
    """The saved tables if the file is whole, of this format and of ``digest``; None otherwise."""
    try:
        document = json.loads(path.read_text())
        if document.get("format") != FORMAT or document.get("digest") != digest:
            return None
        tables = {name: _decode(document["tables"][name]) for name in TABLES}
        return tables, [tuple(p) for p in document["problems"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None

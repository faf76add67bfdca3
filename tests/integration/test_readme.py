"""The README's Python example runs as written (on synthetic files in its layout)."""

import re
import shutil

import numpy as np

from drakehand import synthetic as syn
from tests.conftest import PROJECT_ROOT


def test_readme_example_runs(tmp_path, monkeypatch, right_model):
    text = (PROJECT_ROOT / "README.md").read_text()
    snippet = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=6.0)
    syn.write_synthetic_study(study, tmp_path / "study")
    shutil.copy(tmp_path / "study" / "calibration.toml", tmp_path / "calibration.toml")
    shutil.copytree(tmp_path / "study" / "keypoints" / study.recordings[0].name, tmp_path / "trial_1")
    # The synthetic detector names its keypoints as the reference study did (the "paper28" map).
    assert '"coco_wholebody133"' in snippet
    snippet = snippet.replace('"coco_wholebody133"', '"paper28"')
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(snippet, "README.md", "exec"), namespace)
    result = namespace["end_to_end"]
    assert result.method == "end_to_end" and result.converged
    angle = result.recording("trial_1").coordinate("pro_sup")
    truth = study.recordings[0].coordinates[:, right_model.coordinate_index("pro_sup")]
    assert np.degrees(np.abs(angle - truth)).mean() < 5.0

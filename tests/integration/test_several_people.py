"""``drakehand fit`` on detector files that also hold a bystander: the participant is associated
across views and time with no option, and the fit matches the fit of the participant alone; the
scores' choice follows the bystander and is called a failure."""

import json

import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.cli import main
from drakehand.io.calibration import write_calibration
from drakehand.io.results_files import read_reconstruction_json
from drakehand.model import load_model
from drakehand.synthetic.bystanders import bystander_keypoints, write_mmpose_people, write_openpose_people
from drakehand.synthetic.whole_body import whole_body_keypoints


def scene(model, task, convention, distance, folder, *, cameras, duration, seeds):
    """A synthetic recording's detector keypoints and a more confident bystander's, ``distance`` m
    away; the rig's calibration written to ``folder``. ``seeds``: of the rig, participant, recording."""
    rig = syn.make_rig(cameras, seed=seeds[0])
    participant = syn.make_participant(model, "P01", seeds[1])
    recording = syn.simulate_recording(model, rig, participant, task, duration=duration, seed=seeds[2],
                                       keypoint_convention=convention)
    write_calibration(rig, folder / "calibration.toml", unit="mm")
    return (recording, whole_body_keypoints(model, rig, recording, convention),
            bystander_keypoints(model, rig, recording, convention, "still", distance=distance, score="high"))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 4 s recording of 6 cameras as MMPose COCO-WholeBody files, alone and with a more confident
    bystander 0.8 m away listed first in half of the frames."""
    folder = tmp_path_factory.mktemp("people")
    _, alone, other = scene(load_model("right"), "grasp_ball", "coco_wholebody133", 0.8, folder, cameras=6,
                            duration=4.0, seeds=(2, 1, 3))
    write_mmpose_people([alone], folder / "alone" / "trial")
    write_mmpose_people([alone, other], folder / "with_bystander" / "trial", order="alternating")
    return folder


def fit(files, which, out, *extra):
    return main(["fit", "--calibration", str(files / "calibration.toml"), "--unit", "mm", "--keypoints",
                 str(files / which / "trial"), "--fps", "30", "--keypoint-map", "coco_wholebody133",
                 "--out", str(out), *extra])


def rotations(fit_):
    names = fit_.coordinate_names
    keep = [i for i, n in enumerate(names) if not n.endswith(("_tx", "_ty", "_tz"))]
    return fit_.coordinates[:, keep]


def test_fit_with_a_bystander_matches_the_fit_without(files, tmp_path, capsys):
    status_alone = fit(files, "alone", tmp_path / "alone")
    capsys.readouterr()
    status = fit(files, "with_bystander", tmp_path / "with")
    text = capsys.readouterr().out
    assert status == status_alone
    assert "another person in view in 120 of 120 frames; participant by association" in text
    alone = read_reconstruction_json(tmp_path / "alone" / "end_to_end" / "reconstruction.json").recordings[0]
    with_ = read_reconstruction_json(tmp_path / "with" / "end_to_end" / "reconstruction.json").recordings[0]
    ok = alone.frame_ok & with_.frame_ok
    assert ok.mean() > 0.9
    difference = np.degrees(np.mean(np.abs(rotations(alone)[ok] - rotations(with_)[ok])))
    assert difference < 0.5
    medians = [np.nanmedian(f.diagnostics["reprojection_error_px"]) for f in (alone, with_)]
    assert abs(medians[0] - medians[1]) < 1.0
    # the choice per camera-frame is kept: the participant is in every camera-frame, someone else too
    assert (with_.diagnostics["person_instance"] >= 0).mean() > 0.99
    others = with_.diagnostics["other_people"]
    assert others.min() >= 1 and np.median(others) == 6, np.unique(others, return_counts=True)


def test_the_first_listed_person_mixes_two_people_and_fails(files, tmp_path, capsys):
    # person 0: the bystander in half of the frames (the files' order): a fit of neither person
    status = fit(files, "with_bystander", tmp_path / "first", "--person", "0")
    text = capsys.readouterr().out
    assert status == 1 and "reprojection_too_large" in text
    result = json.loads((tmp_path / "first" / "end_to_end" / "reconstruction.json").read_text())
    assert result["recordings"][0]["status"] == "reprojection_too_large"


def test_the_best_score_follows_the_more_confident_bystander(files, tmp_path, capsys):
    # "best": the bystander in every camera-frame, a consistent fit of the wrong person (what the
    # association avoids): its thorax 0.8 m from the participant's
    fit(files, "with_bystander", tmp_path / "best", "--person", "best")
    fit(files, "with_bystander", tmp_path / "auto")
    capsys.readouterr()
    best, auto = (read_reconstruction_json(tmp_path / name / "end_to_end" / "reconstruction.json").recordings[0]
                  for name in ("best", "auto"))
    thorax = [best.coordinate_names.index(n) for n in ("thorax_tx", "thorax_ty", "thorax_tz")]
    apart = np.linalg.norm(best.coordinates[:, thorax] - auto.coordinates[:, thorax], axis=1)
    assert 0.6 < np.median(apart) < 1.0


def test_openpose_files_with_a_bystander_listed_first(tmp_path, capsys):
    recording, alone, other = scene(load_model("both"), "ball_pass", "openpose_body25b", 0.6, tmp_path, cameras=5,
                                    duration=2.0, seeds=(4, 2, 1))
    write_openpose_people([alone, other], tmp_path / "trial", order="bystander_first")
    status = main(["two-stage", "--calibration", str(tmp_path / "calibration.toml"), "--unit", "mm", "--keypoints",
                   str(tmp_path / "trial"), "--fps", "30", "--keypoint-map", "openpose_body25b", "--side", "both",
                   "--out", str(tmp_path / "out")])
    text = capsys.readouterr().out
    assert status in (0, 3) and "another person in view in 60 of 60 frames" in text
    fit_ = read_reconstruction_json(tmp_path / "out" / "two_stage" / "reconstruction.json").recordings[0]
    thorax = [fit_.coordinate_names.index(n) for n in fit_.coordinate_names if n.startswith("thorax_t")]
    true_thorax = recording.coordinates[:, thorax]
    assert np.nanmax(np.abs(fit_.coordinates[:, thorax] - true_thorax)) < 0.05  # m: the participant's thorax

"""Malformed calibration, keypoint, manifest and options files through the command line: each gives
exit status 2 and one line on stderr naming the file and the field, never a traceback, never a fit
on broken data."""

import json
import re
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import tomli_w
import tomllib

from drakehand import synthetic as syn
from drakehand.cli import main


@pytest.fixture(scope="module")
def base(right_model, tmp_path_factory):
    """A synthetic study on disk: calibration (mm), MMPose keypoints per camera, a manifest."""
    folder = tmp_path_factory.mktemp("base")
    study = syn.make_study(right_model, n_participants=1, tasks=("asl_b",), duration=2.0, seed=5)
    syn.write_synthetic_study(study, folder)
    return folder


def toml_edit(path, change):
    document = tomllib.loads(path.read_text())
    change(document)
    path.write_text(tomli_w.dumps(document))


def json_edit(path, change):
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))


def cam(name):  # a calibration table of the anipose file
    return lambda d: d[f"cam_{int(name) - 1}"]


def frames(document):
    return document["instance_info"]


REC = "P01_asl_b_1"


def normalised(document):  # pixels divided by the image size (2048 x 1536), as MediaPipe writes them
    for frame in frames(document):
        for instance in frame["instances"]:
            instance["keypoints"] = [[x / 2048, y / 1536] for x, y in instance["keypoints"]]


def scaled_scores(factor):
    def change(document):
        for frame in frames(document):
            for instance in frame["instances"]:
                instance["keypoint_scores"] = [factor * s for s in instance["keypoint_scores"]]
    return change
CALIBRATION = [  # (id, change of calibration.toml, expected message)
    ("matrix-shape", lambda p: toml_edit(p, lambda d: cam(1)(d).update(matrix=[[1.0, 0.0], [0.0, 1.0]])),
     r"calibration\.toml: \[cam_0\]\.matrix: expected a 3x3 array of numbers"),
    ("matrix-string", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][0].__setitem__(0, "f")),
     r"calibration\.toml: \[cam_0\]\.matrix: expected a 3x3 array of numbers"),
    ("matrix-nan", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][1].__setitem__(2, float("nan"))),
     r"calibration\.toml: \[cam_0\]\.matrix: expected finite numbers"),
    ("translation-inf", lambda p: toml_edit(p, lambda d: cam(2)(d).update(translation=[float("inf"), 0, 0])),
     r"calibration\.toml: \[cam_1\]\.translation: expected finite numbers"),
    ("rotation-not-rotation", lambda p: toml_edit(p, lambda d: cam(1)(d).update(
        rotation=[[1.0, 0, 0], [0, 2.0, 0], [0, 0, 1.0]])),
     r"calibration\.toml: \[cam_0\]\.rotation: the 3x3 matrix is not a rotation"),
    ("rotation-length", lambda p: toml_edit(p, lambda d: cam(1)(d).update(rotation=[0.1, 0.2])),
     r"calibration\.toml: \[cam_0\]\.rotation: expected a Rodrigues vector"),
    ("distortions-thin-prism", lambda p: toml_edit(p, lambda d: cam(1)(d).update(
        distortions=[0.1, 0, 0, 0, 0, 0, 0, 0.3])),
     r"calibration\.toml: \[cam_0\]\.distortions: 8 coefficients with non-zero rational"),
    ("distortions-string", lambda p: toml_edit(p, lambda d: cam(1)(d).update(distortions="none")),
     r"calibration\.toml: \[cam_0\]\.distortions: expected 4 or 5 numbers"),
    ("size-negative", lambda p: toml_edit(p, lambda d: cam(1)(d).update(size=[-2048, 1536])),
     r"calibration\.toml: \[cam_0\]\.size: expected \[width, height\] in whole pixels"),
    ("size-three", lambda p: toml_edit(p, lambda d: cam(1)(d).update(size=[2048, 1536, 3])),
     r"calibration\.toml: \[cam_0\]\.size: expected \[width, height\]"),
    ("focal-zero", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][0].__setitem__(0, 0.0)),
     r"calibration\.toml: \[cam_0\]\.matrix: focal lengths fx = 0"),
    ("focal-absurd", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][1].__setitem__(1, 1e9)),
     r"calibration\.toml: \[cam_0\]\.matrix: focal lengths .* are implausible"),
    ("principal-point", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][0].__setitem__(2, 1e6)),
     r"calibration\.toml: \[cam_0\]\.matrix: principal point .* lies far outside"),
    ("skew", lambda p: toml_edit(p, lambda d: cam(1)(d)["matrix"][0].__setitem__(1, 3.0)),
     r"calibration\.toml: \[cam_0\]: camera 'cam_1': K: skew"),
    ("no-translation", lambda p: toml_edit(p, lambda d: cam(1)(d).pop("translation")),
     r"calibration\.toml: \[cam_0\]\.translation: missing field"),
    ("fisheye", lambda p: toml_edit(p, lambda d: cam(1)(d).update(fisheye=True)),
     r"calibration\.toml: \[cam_0\]\.fisheye: fisheye cameras are not supported"),
    ("duplicate-names", lambda p: toml_edit(p, lambda d: cam(2)(d).update(name="cam_1")),
     r"calibration\.toml: duplicate camera names"),
    ("not-toml", lambda p: p.write_text("[cam_0\nname = 3"), r"calibration\.toml: not valid TOML"),
    ("not-utf8", lambda p: p.write_bytes(b"\xff\xfe\x00bad"), r"calibration\.toml: not valid TOML"),
    ("no-cameras", lambda p: p.write_text("[metadata]\nerror = 0.1\n"),
     r"calibration\.toml: no camera tables"),
    ("a-folder", lambda p: (p.unlink(), p.mkdir()), r"calibration\.toml: is a folder, expected a TOML file"),
    ("missing", lambda p: p.unlink(), r"calibration\.toml: file not found"),
    ("toml-deep", lambda p: p.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n"),
     r"calibration\.toml: not valid TOML here: nested deeper than \d+ levels"),
    ("one-pose-for-all", lambda p: toml_edit(p, lambda d: [d[k].update(rotation=d["cam_0"]["rotation"],
                                                                      translation=d["cam_0"]["translation"])
                                                           for k in d if k.startswith("cam_")]),
     r"calibration\.toml: cameras 'cam_1' and 'cam_2' have the same pose \(rotation and translation\): one "
     r"camera's calibration copied for another\?"),
    ("one-pose-for-two", lambda p: toml_edit(p, lambda d: d["cam_3"].update(rotation=d["cam_2"]["rotation"],
                                                                            translation=d["cam_2"]["translation"])),
     r"calibration\.toml: cameras 'cam_3' and 'cam_4' have the same pose"),
    ("metres-as-mm", lambda p: toml_edit(p, lambda d: [d[k].update(translation=[v / 1000 for v in d[k]["translation"]])
                                                       for k in d if k.startswith("cam_")]),
     r"calibration\.toml: unit: with unit='mm' the cameras are a median .* is the unit 'm'\?"),
]

KEYPOINTS = [  # (id, change of the recording's keypoint folder, expected message)
    ("json-broken", lambda f: (f / "cam_2.json").write_text("{ not json"), r"cam_2\.json: not valid JSON"),
    ("json-deep", lambda f: (f / "cam_2.json").write_text("[" * 100_000 + "]" * 100_000),
     r"cam_2\.json: not keypoint JSON \(nested deeper than \d+ levels\)"),
    ("json-list-top", lambda f: (f / "cam_2.json").write_text("3"),
     r"cam_2\.json: expected a list of frames or instances"),
    ("keypoints-strings", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3]["instances"][0].update(
        keypoints=[["a", "b"]] * 28)), r"cam_2\.json: \[3\]: instances\[0\]\.keypoints: expected numbers"),
    ("score-fifty", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3]["instances"][0][
        "keypoint_scores"].__setitem__(4, 50.0)),
     r"cam_2\.json: \[3\]: instances\[0\]\.keypoint_scores: expected scores in \[0, 10\], got 50"),
    ("score-negative", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3]["instances"][0][
        "keypoint_scores"].__setitem__(4, -0.5)),
     r"cam_2\.json: \[3\]: instances\[0\]\.keypoint_scores: expected scores in \[0, 10\], got -0\.5"),
    ("scores-count", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3]["instances"][0].update(
        keypoint_scores=[0.9])),
     r"cam_2\.json: \[3\]: instances\[0\]: expected keypoints \[\[x, y\], \.\.\.\] and as many"),
    ("frame-id-string", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3].update(frame_id="three")),
     r"cam_2\.json: \[3\]\.frame_id: expected an integer >= 0, got 'three'"),
    ("frame-id-duplicate", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[3].update(frame_id=2)),
     r"cam_2\.json: \[3\]\.frame_id: frame 2 appears twice"),
    ("frames-offset", lambda f: json_edit(f / "cam_2.json", lambda d: [x.update(frame_id=x["frame_id"] + 1000)
                                                                       for x in frames(d)]),
     r"the cameras' frame numbers do not line up"),
    ("frames-truncated", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d).__delitem__(slice(5, None))),
     r"cam_2\.json: camera 'cam_2' has 5 frames where the recording spans 60"),
    ("frames-empty", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d).clear()), r"cam_2\.json: no frames"),
    ("instances-not-list", lambda f: json_edit(f / "cam_2.json", lambda d: frames(d)[0].update(instances=3)),
     r"cam_2\.json: \[0\]: expected a list of instances"),
    ("camera-missing", lambda f: (f / "cam_8.json").unlink(),
     r"P01_asl_b_1: cameras \[.*\] are not the calibration's \[.*\]; missing \['cam_8'\]"),
    ("camera-extra", lambda f: shutil.copy(f / "cam_1.json", f / "cam_9.json"),
     r"P01_asl_b_1: cameras .* not calibrated \['cam_9'\]"),
    ("id2name-keys", lambda f: json_edit(f / "cam_1.json", lambda d: d["meta_info"].update(
        keypoint_id2name={"a": "wrist"})), r"cam_1\.json: meta_info\.keypoint_id2name: expected keys 0, 1, 2"),
    ("normalised-coordinates", lambda f: [json_edit(p, normalised) for p in f.glob("cam_*.json")],
     r"recording 'P01_asl_b_1': every keypoint lies in \[0, 1\]: normalised coordinates \(as MediaPipe writes "
     r"them\)\? .*2048x1536 for 'cam_1'\): multiply u by the width and v by the height"),
    ("confidences-below-threshold", lambda f: [json_edit(p, scaled_scores(0.2)) for p in f.glob("cam_*.json")],
     r"recording 'P01_asl_b_1': no keypoint has confidence >= 0\.25 \(the highest is 0\.[12]\d*\): the detector's "
     r"scores on another scale\?"),
    ("one-usable-camera", lambda f: [json_edit(p, scaled_scores(0.2)) for p in f.glob("cam_*.json")
                                     if p.name != "cam_5.json"],
     r"recording 'P01_asl_b_1': only camera 'cam_5' has keypoints with confidence >= 0\.25: .*needs two cameras"),
    ("folder-empty", lambda f: [p.unlink() for p in f.glob("*.json")],
     r"P01_asl_b_1: expected a \.npz or \.csv file, or a folder of per-camera"),
    ("folder-missing", lambda f: shutil.rmtree(f), r"P01_asl_b_1: no such file or folder"),
]


def run_cli(arguments, capsys):
    code = main(arguments)
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if ": error: " in line]
    return code, errors, err


def two_stage_arguments(folder, out):
    return ["two-stage", "--calibration", str(folder / "calibration.toml"), "--unit", "mm", "--keypoints",
            str(folder / "keypoints" / REC), "--fps", "30", "--out", str(out)]


@pytest.mark.parametrize("case", CALIBRATION + KEYPOINTS, ids=[c[0] for c in CALIBRATION + KEYPOINTS])
def test_calibration_and_keypoint_files(base, tmp_path, capsys, case):
    label, change, message = case
    folder = tmp_path / "in"
    shutil.copytree(base, folder)
    target = folder / "calibration.toml" if case in CALIBRATION else folder / "keypoints" / REC
    change(target)
    code, errors, err = run_cli(two_stage_arguments(folder, tmp_path / "out"), capsys)
    assert code == 2, err
    assert len(errors) == 1 and errors[0].startswith("drakehand two-stage: error: "), err
    assert not any("Traceback" in line for line in err)
    assert re.search(message, errors[0]), errors[0]
    assert not (tmp_path / "out" / "two_stage").exists()  # nothing fitted, nothing written


def write_csv(folder, text):
    path = folder / "k.csv"
    path.write_text(text)
    return path


FILES = [  # (id, writes a keypoint file and returns its path, expected message)
    ("csv-missing-column", lambda f: write_csv(f, "camera,frame,keypoint,u,confidence\ncam_1,0,wrist,1,0.9\n"),
     r"k\.csv: missing columns \['v'\]"),
    ("csv-two-names", lambda f: write_csv(f, "camera,frame,keypoint,u,x,v,confidence\ncam_1,0,wrist,1,1,2,0.9\n"),
     r"k\.csv: columns \['u', 'x'\] both mean 'u'; keep one"),
    ("csv-ids-no-map", lambda f: write_csv(f, "camera,frame,id,x,y\ncam_1,0,3,1,2\n"),
     r"k\.csv: column 'id' holds indices: name the convention"),
    ("csv-strings", lambda f: write_csv(f, "camera,frame,keypoint,u,v,confidence\ncam_1,0,wrist,left,2,0.9\n"),
     r"k\.csv: column 'u': expected numbers"),
    ("csv-duplicates", lambda f: write_csv(f, "camera,frame,keypoint,u,v,confidence\n" + "cam_1,0,wrist,1,2,0.9\n" * 2),
     r"k\.csv: row 3: camera 'cam_1', frame 0, keypoint 'wrist' appears twice"),
    ("csv-negative-frame", lambda f: write_csv(f, "camera,frame,keypoint,u,v,confidence\ncam_1,-1,wrist,1,2,0.9\n"),
     r"k\.csv: column 'frame': expected integers >= 0"),
    ("csv-empty", lambda f: write_csv(f, ""), r"k\.csv: not a readable CSV file"),
    ("npz-missing-arrays", lambda f: (np.savez(f / "k.npz", other=np.zeros(2)), f / "k.npz")[1],
     r"k\.npz: missing arrays \['keypoints'"),
    ("npz-pickle", lambda f: (np.savez(f / "k.npz", keypoints=np.zeros((1, 1, 1, 3)),
                                       camera_names=np.array([{"a": 1}], dtype=object),
                                       keypoint_names=np.array(["k"]), fps=np.array(30.0)), f / "k.npz")[1],
     r"k\.npz"),
    ("npz-not-zip", lambda f: ((f / "k.npz").write_text("nope"), f / "k.npz")[1], r"k\.npz: not a readable \.npz"),
    ("openpose-triplets", lambda f: _openpose(f, {"people": [{"pose_keypoints_2d": [1, 2]}]}),
     r"f_0\.json: people\[0\]\.pose_keypoints_2d: expected x, y, c triplets"),
    ("openpose-strings", lambda f: _openpose(f, {"people": [{"pose_keypoints_2d": ["x"] * 75}]}),
     r"f_0\.json: people\[0\]\.pose_keypoints_2d: expected numbers"),
    ("openpose-no-people", lambda f: _openpose(f, {"version": 1.3}),
     r"f_0\.json: expected an object with a 'people' list"),
]


def _openpose(folder, document):
    camera = folder / "op" / "cam_1"
    camera.mkdir(parents=True)
    (camera / "f_0.json").write_text(json.dumps(document))
    return folder / "op"


@pytest.mark.parametrize("case", FILES, ids=[c[0] for c in FILES])
def test_other_keypoint_formats(base, tmp_path, capsys, case):
    label, write, message = case
    path = write(tmp_path)
    arguments = ["fit", "--calibration", str(base / "calibration.toml"), "--unit", "mm", "--keypoints",
                 str(path), "--fps", "30", "--out", str(tmp_path / "out")]
    code, errors, err = run_cli(arguments, capsys)
    assert code == 2 and len(errors) == 1 and re.search(message, errors[0]), err


def manifest_edit(change):
    return lambda p: toml_edit(p, change)


MANIFESTS = [  # (id, change of manifest.toml or the study folder, expected message)
    ("unknown-study-field", manifest_edit(lambda d: d["study"].update(colour="red")),
     r"manifest\.toml: \[study\]: unknown field\(s\) \['colour'\]"),
    ("unit-invalid", manifest_edit(lambda d: d["study"].update(unit="cm")),
     r"manifest\.toml: \[study\]\.unit: expected one of \['m', 'mm'\], got 'cm'"),
    ("name-is-a-path", manifest_edit(lambda d: d["recordings"][0].update(name="../escape")),
     r"manifest\.toml: \[\[recordings\]\] #1 \('\.\./escape'\)\.name: expected a name usable as a file name"),
    ("participant-absolute", manifest_edit(lambda d: d["recordings"][0].update(participant="/tmp/p")),
     r"manifest\.toml: \[\[recordings\]\] #1 \('P01_asl_b_1'\)\.participant: expected a name usable"),
    ("recording-twice", manifest_edit(lambda d: d["recordings"].append(dict(d["recordings"][0]))),
     r"manifest\.toml: \[\[recordings\]\] #2 \('P01_asl_b_1'\)\.name: duplicate recording name"),
    ("paradigm", manifest_edit(lambda d: d["recordings"][0].update(paradigm="dance")),
     r"manifest\.toml: \[\[recordings\]\] #1 \('P01_asl_b_1'\)\.paradigm: expected one of"),
    ("no-calibration", manifest_edit(lambda d: d["study"].pop("calibration")),
     r"manifest\.toml: \[\[recordings\]\] #1 \('P01_asl_b_1'\)\.calibration: missing"),
    ("no-recordings", manifest_edit(lambda d: d.pop("recordings")),
     r"manifest\.toml: \[\[recordings\]\]: expected at least one recording"),
    ("align-invalid", manifest_edit(lambda d: d["study"].update(align="nearest")),
     r"manifest\.toml: \[study\]\.align: expected one of \['frame_id', 'first_frame'\]"),
    ("fps-string", manifest_edit(lambda d: d["study"].update(fps="thirty")),
     r"manifest\.toml: \[study\]\.fps: expected a number, got 'thirty'"),
    ("fps-inf", manifest_edit(lambda d: d["study"].update(fps=float("inf"))),
     r"manifest\.toml: \[study\]\.fps: expected a finite number, got inf"),
    ("keypoints-twice", manifest_edit(lambda d: d["recordings"].append({**d["recordings"][0], "name": "P01_copy"})),
     r"manifest\.toml: \[\[recordings\]\] #2 \('P01_copy'\)\.keypoints: .*keypoints/P01_asl_b_1 is also the "
     r"keypoints of recording 'P01_asl_b_1'"),
    ("keypoints-twice-spelled-apart", manifest_edit(lambda d: d["recordings"].append(
        {**d["recordings"][0], "name": "P01_copy", "keypoints": "keypoints/../keypoints/P01_asl_b_1/"})),
     r"#2 \('P01_copy'\)\.keypoints: .* is also the keypoints of recording 'P01_asl_b_1'"),
    *[(f"participant-{name}", manifest_edit(lambda d, name=name: d["recordings"][0].update(participant=name)),
       rf"manifest\.toml: \[\[recordings\]\] #1 \('P01_asl_b_1'\)\.participant: '{re.escape(name)}' is the name of "
       r"one of the study's own outputs") for name in ("report.html", "status.json", "tables", "Figures", "stats")],
]

CONFIGS = [  # (id, methods TOML text, expected message)
    ("unknown-key", "[end_to_end]\nsmoothnes_weight = 3.0\n",
     r"m\.toml: \[end_to_end\]: unknown field\(s\) \['smoothnes_weight'\]; known fields: "
     r"\['camera_priors', 'camera_rounds', 'fit_offsets', "),
    ("inverted-bounds", "[end_to_end]\nscale_bounds = [1.4, 0.7]\n",
     r"m\.toml: \[end_to_end\]: scale_bounds: expected \(low, high\) with 0 < low < 1 < high"),
    ("negative-iterations", "[end_to_end]\nmax_iterations = -5\n",
     r"m\.toml: \[end_to_end\]: max_iterations: expected >= 1, got -5"),
    ("solver-type", "[end_to_end]\nsolver = 3\n", r"m\.toml: \[end_to_end\]\.solver: expected a string, got 3"),
    ("solver-name", "[end_to_end]\nsolver = \"newton\"\n",
     r"m\.toml: \[end_to_end\]: solver: expected one of \['lm', 'ceres', 'snopt', 'ipopt', 'al'\]"),
    ("health-fractions", "[health]\nwarn_flagged_fraction = 0.5\nmax_flagged_fraction = 0.1\n",
     r"m\.toml: \[health\]: warn_flagged_fraction, max_flagged_fraction: expected 0 <= warn <= max <= 1"),
    ("ik-tolerance", "[two_stage.ik]\ntolerance = 0.0\n",
     r"m\.toml: \[two_stage\.ik\]: tolerance: expected in \(0, 1\)"),
    ("scaling-bounds", "[two_stage.scaling]\nscale_bounds = [0.5, 0.9]\n",
     r"m\.toml: \[two_stage\.scaling\]: scale_bounds: expected \(low, high\) with 0 < low < 1 < high"),
    ("unknown-section", "[end_to_end.lossy]\nkind = \"huber\"\n",
     r"m\.toml: \[end_to_end\]: unknown field\(s\) \['lossy'\]"),
    ("loss-scale", "[end_to_end.loss]\nscale_px = -1.0\n",
     r"m\.toml: \[end_to_end\.loss\]: robust loss scale_px: expected > 0, got -1\.0"),
    ("loss-scale-inf", "[end_to_end.loss]\nscale_px = inf\n",
     r"m\.toml: \[end_to_end\.loss\]\.scale_px: expected a finite number, got inf"),
    ("weight-nan", "[end_to_end]\nsmoothness_weight = nan\n",
     r"m\.toml: \[end_to_end\]\.smoothness_weight: expected a finite number, got nan"),
    ("bounds-inf", "[two_stage.scaling]\nscale_bounds = [0.5, inf]\n",
     r"m\.toml: \[two_stage\.scaling\]\.scale_bounds: expected finite numbers, got \[0\.5, inf\]"),
    ("ratio-sd-inf", "[end_to_end.priors]\nratio_sd = { \"fingers/hand\" = inf }\n",
     r"m\.toml: \[end_to_end\.priors\]\.ratio_sd: expected finite numbers"),
]


@pytest.mark.parametrize("case", MANIFESTS, ids=[c[0] for c in MANIFESTS])
def test_manifests(base, tmp_path, capsys, case):
    label, change, message = case
    folder = tmp_path / "in"
    shutil.copytree(base, folder)
    change(folder / "manifest.toml")
    code, errors, err = run_cli(["study", "run", str(folder / "manifest.toml"), "--out", str(tmp_path / "out"),
                                 "--no-progress"], capsys)
    assert code == 2 and len(errors) == 1 and re.search(message, errors[0]), err
    assert not (tmp_path / "out").exists()  # refused before any work


@pytest.mark.parametrize("case", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_methods_options(base, tmp_path, capsys, case):
    label, text, message = case
    (tmp_path / "m.toml").write_text(text)
    code, errors, err = run_cli(["fit", "--calibration", str(base / "calibration.toml"), "--unit", "mm",
                                 "--keypoints", str(base / "keypoints" / REC), "--fps", "30", "--config",
                                 str(tmp_path / "m.toml"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and len(errors) == 1 and re.search(message, errors[0]), err
    assert not (tmp_path / "out" / "end_to_end").exists()


def fit_arguments(folder, keypoints, out):
    return ["fit", "--calibration", str(folder / "calibration.toml"), "--unit", "mm", "--keypoints", str(keypoints),
            "--fps", "30", "--out", str(out)]


def test_an_output_folder_among_the_inputs_is_refused_before_any_work(base, tmp_path, capsys):
    """Results written into a keypoint folder are read as a camera by the next run: refused, and so
    is an input inside a folder the study writes and replaces (a participant's results)."""
    folder = tmp_path / "in"
    shutil.copytree(base, folder)
    keypoints = folder / "keypoints" / REC
    before = sorted(keypoints.rglob("*"))
    for out, where in ((keypoints, "the"), (keypoints / "results", "inside the")):
        code, errors, err = run_cli(fit_arguments(folder, keypoints, out), capsys)
        assert code == 2 and len(errors) == 1, err
        assert re.search(rf"--out .*: is {where} folder of the --keypoints .*{REC} .*read as input next time",
                         errors[0]), errors[0]
        assert sorted(keypoints.rglob("*")) == before  # nothing written there
    code, errors, err = run_cli(["study", "run", str(folder / "manifest.toml"), "--out", str(keypoints / "out"),
                                 "--no-progress"], capsys)
    assert code == 2 and len(errors) == 1, err
    assert re.search(rf"out .*: is inside the folder of the keypoints of recording '{REC}'", errors[0]), errors[0]
    assert sorted(keypoints.rglob("*")) == before
    results = tmp_path / "results"
    (results / "P01").mkdir(parents=True)
    shutil.move(keypoints, results / "P01" / REC)
    toml_edit(folder / "manifest.toml", lambda d: d["recordings"][0].update(keypoints=str(results / "P01" / REC)))
    code, errors, err = run_cli(["study", "run", str(folder / "manifest.toml"), "--out", str(results),
                                 "--no-progress"], capsys)
    assert code == 2 and len(errors) == 1, err
    assert re.search(rf"the keypoints of recording '{REC}' .* is inside .*results/P01, where results are written",
                     errors[0]), errors[0]
    assert sorted(p.name for p in results.iterdir()) == ["P01"]  # no status, no lock left behind


def test_a_missing_extra_is_bad_input_named_with_its_install_line(base, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed: importing it fails
    code, errors, err = run_cli(["study", "run", str(base / "manifest.toml"), "--out", str(tmp_path / "out"),
                                 "--engine", "dask", "--no-progress"], capsys)
    assert code == 2 and len(errors) == 1, err
    assert errors[0] == ("drakehand study: error: engine 'dask' needs dask.distributed: "
                         "pip install 'drakehand[cluster]'")
    assert not (tmp_path / "out").exists()


def test_a_second_study_run_on_one_folder_is_refused_naming_the_first(base, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    running = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / ".drakehand.lock").write_text(json.dumps({"pid": running.pid, "host": socket.gethostname(),
                                                          "purpose": "drakehand study run", "started": "now"}))
        code, errors, err = run_cli(["study", "run", str(base / "manifest.toml"), "--out", str(out),
                                     "--no-progress"], capsys)
    finally:
        running.kill()
        running.wait()
    assert code == 2 and len(errors) == 1, err
    assert re.search(rf"{out}: in use by drakehand study run \(pid {running.pid} on {re.escape(socket.gethostname())}"
                     r", started now\); wait for it to finish, or delete .*\.drakehand\.lock", errors[0]), errors[0]
    assert sorted(p.name for p in out.iterdir()) == [".drakehand.lock"]  # nothing of the refused run


def doubled_rate(document):  # every frame twice: a camera recorded at 60 fps beside 30 fps ones
    frames = []
    for frame in document["instance_info"]:
        frames += [{**frame, "frame_id": 2 * frame["frame_id"]}, {**frame, "frame_id": 2 * frame["frame_id"] + 1}]
    document["instance_info"] = frames


CAMERA_FAULTS = [  # (id, change of the study folder, the warning expected)
    ("image-size-halved", lambda f: toml_edit(f / "calibration.toml", lambda d: cam(2)(d).update(
        size=[s // 2 for s in cam(2)(d)["size"]])),
     r"camera_outside_image: camera 'cam_2': \d+% of its keypoints lie outside its calibrated 1024x768 image"),
    ("camera-saw-nothing", lambda f: json_edit(f / "keypoints" / REC / "cam_3.json", lambda d: [
        x.update(instances=[]) for x in frames(d)]), r"camera_empty: camera 'cam_3' saw no keypoint in any frame"),
    ("camera-at-60-fps", lambda f: json_edit(f / "keypoints" / REC / "cam_4.json", doubled_rate),
     r"frame_rate: camera 'cam_4' has detections over 120 frames where the cameras' span a median 60 \(2\.00x\)"),
]


@pytest.mark.parametrize("case", CAMERA_FAULTS, ids=[c[0] for c in CAMERA_FAULTS])
def test_a_faulty_camera_is_named_in_a_warning(base, tmp_path, capsys, case):
    """Both methods finish (exit 3, or 1 where half the frames rest on one camera) and say which camera
    is wrong and how, not only a generic flag."""
    label, change, message = case
    folder = tmp_path / "in"
    shutil.copytree(base, folder)
    change(folder)
    for arguments in (two_stage_arguments(folder, tmp_path / "out"),
                      fit_arguments(folder, folder / "keypoints" / REC, tmp_path / "out")):
        code = main(arguments)
        printed = capsys.readouterr()
        assert code in (1, 3) and re.search(message, printed.out), (code, printed.out, printed.err)


def test_an_error_after_the_fit_began_is_a_failure_not_bad_input(base, tmp_path, capsys, monkeypatch):
    """Exit 2 says nothing was fitted: an error while fitting or writing the results is exit 1."""
    import drakehand.io.results_files as results_files

    def unwritable(model, result, folder):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(results_files, "write_reconstruction_outputs", unwritable)
    for arguments in (two_stage_arguments(base, tmp_path / "out"), fit_arguments(base, base / "keypoints" / REC,
                                                                                  tmp_path / "out")):
        code = main(arguments)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 1 and len(err) == 1, err
        assert re.search(r"^drakehand (two-stage|fit): failed: PermissionError: \[Errno 13\] Permission denied: "
                         r"'.*out' \(rerun with --traceback", err[0]), err


def test_a_study_that_fails_after_its_fits_is_exit_1_not_bad_input(base, tmp_path, capsys, monkeypatch):
    import drakehand.study.report as report

    def broken(*args, **kwargs):
        raise ValueError("the report's figure could not be drawn")

    monkeypatch.setattr(report, "build_report", broken)
    code, errors, err = run_cli(["study", "run", str(base / "manifest.toml"), "--out", str(tmp_path / "out"),
                                 "--no-progress"], capsys)
    assert code == 1 and not errors, err
    assert err[-1].startswith("drakehand study: failed: StudyFailed: ValueError: the report's figure could not "
                              "be drawn"), err
    assert (tmp_path / "out" / "P01" / "end_to_end" / "reconstruction.json").is_file()  # the fits are kept
    assert not (tmp_path / "out" / ".drakehand.lock").exists()


def test_the_suite_is_as_large_as_promised():
    assert len(CALIBRATION) + len(KEYPOINTS) + len(FILES) + len(MANIFESTS) + len(CONFIGS) >= 40

"""The ``PATH[@MAP]+PATH[@MAP]`` spec of one recording's keypoints from several detectors: its
parts, each part's keypoint map, URLs (whose paths may hold '@'), paths that exist taken whole,
and the manifest's parts resolved against its folder."""

from pathlib import Path

import pytest

from drakehand.io.keypoint_files import keypoint_sources
from drakehand.study.manifest import _keypoints_source


def test_parts_and_their_maps():
    assert keypoint_sources("body_json@openpose_body25b+hands.csv@hand21") == [
        (Path("body_json"), "openpose_body25b"), (Path("hands.csv"), "hand21")]
    # a part without a map takes the default one; a single path is one part
    assert keypoint_sources("body+hands.csv@hand21", "coco_wholebody133") == [
        (Path("body"), "coco_wholebody133"), (Path("hands.csv"), "hand21")]
    assert keypoint_sources("folder/kp.npz") == [(Path("folder/kp.npz"), None)]
    assert keypoint_sources("folder/kp.npz", "hand21") == [(Path("folder/kp.npz"), "hand21")]
    # a map given as a file keeps its path
    assert keypoint_sources("a@maps/mine.toml+b") == [(Path("a"), "maps/mine.toml"), (Path("b"), None)]


def test_a_path_that_exists_is_taken_whole(tmp_path):
    odd = tmp_path / "body+hands@v2"
    odd.mkdir()
    assert keypoint_sources(str(odd), "hand21") == [(odd, "hand21")]
    assert keypoint_sources(f"{tmp_path}/body+hands@v3") == [(tmp_path / "body", None), (Path("hands"), "v3")]


def test_a_urls_map_follows_its_last_at():
    pytest.importorskip("upath")
    parts = keypoint_sources("memory://bucket/run@2/body@openpose_body25b+memory://bucket/hands.csv")
    assert [(str(path), name) for path, name in parts] == [
        ("memory://bucket/run@2/body", "openpose_body25b"), ("memory://bucket/hands.csv", None)]


@pytest.mark.parametrize("spec", ["a++b", "a+", "@hand21", "a+@hand21"])
def test_an_empty_part_is_refused(spec):
    with pytest.raises(ValueError, match=r"expected PATH\[@MAP\] parts joined by '\+', got an empty part"):
        keypoint_sources(spec)


def test_the_manifest_resolves_each_part_and_map_file_against_its_folder(tmp_path):
    assert _keypoints_source(tmp_path, "kp/body@openpose_body25b+kp/hands.csv@maps/mine.toml+kp/face") == (
        f"{tmp_path}/kp/body@openpose_body25b+{tmp_path}/kp/hands.csv@{tmp_path}/maps/mine.toml+{tmp_path}/kp/face")
    assert _keypoints_source(tmp_path, "kp/P01") == tmp_path / "kp" / "P01"

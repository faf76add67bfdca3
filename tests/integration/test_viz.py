"""Meshcat scenes: export to a self-contained HTML file, and a real browser renders the model."""

import os
import shutil
import time

import cv2
import numpy as np
import pytest

from drakehand import synthetic as syn
from drakehand.model.reprojection import project_markers
from drakehand.two_stage import fit_two_stage
from drakehand.viz.meshcat_scene import show_reconstructions, start_meshcat


@pytest.fixture(scope="module")
def scene(right_model, tmp_path_factory):
    study = syn.make_study(right_model, n_participants=1, tasks=("grasp_ball",), duration=1.0, seed=1)
    rec = study.recordings[0]
    result = fit_two_stage(right_model, study.rig, {rec.name: rec.keypoints})
    participant = study.participants[0]
    path = tmp_path_factory.mktemp("scene") / "scene.html"
    meshcat = start_meshcat()
    show_reconstructions(right_model, [result], rec.name, truth=rec.coordinates,
                         true_scales=participant.scales, true_offsets=participant.offsets,
                         rig=study.rig, keypoints=rec.keypoints, rays_frame=0, meshcat=meshcat,
                         side_by_side_m=0.0,
                         html_path=path)
    return meshcat, path


def test_meshcat_serves_on_localhost_and_exports_a_self_contained_recording(scene):
    meshcat, path = scene
    assert meshcat.web_url().startswith("http://localhost:")
    for scene_path in ("/drake/model/two_stage_0", "/drake/model/truth_1", "/drake/cameras/cam_1",
                       "/drake/markers/two_stage_0/index_tip", "/drake/rays/cam_1"):
        assert meshcat.HasPath(scene_path), scene_path
    text = path.read_text()
    assert len(text) > 1_000_000  # three.js and the scene (with its animation) are inlined
    assert "<script src=\"http" not in text  # nothing fetched: opens offline


def model_pixels(image):
    b, g, r = (image[..., i].astype(int) for i in range(3))
    orange = (r > 200) & (g > 80) & (g < 190) & (b < 90)  # two-stage model (1.0, 0.5, 0.05)
    green = (g > 120) & (r < 140) & (b < 140) & (g - r > 30)  # ground truth (0.2, 0.7, 0.3)
    return orange.sum(), green.sum()


def missing(message):
    """A part of the real-browser test is not installed: a failure where .ci/run requires the test
    (it sets DRAKEHAND_REQUIRE_BROWSER=1 and installs chromium and chromedriver; make test installs
    selenium with the test extra), else a skip."""
    if os.environ.get("DRAKEHAND_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{message}; DRAKEHAND_REQUIRE_BROWSER=1 requires the real-browser test")
    pytest.skip(message)


def screenshot(html, png, wait_s=30.0):
    """Open the page in headless Chromium through ChromeDriver, wait until the scene is drawn
    (a WebGL canvas showing the model's colours), and save a screenshot."""
    try:
        import selenium.webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        missing("selenium is not installed (it is in the test extra)")
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = shutil.which("chromedriver")
    if browser is None or driver_path is None:
        missing("chromium / chromedriver are not installed (.ci/run installs the Debian packages)")
    options = Options()
    options.binary_location = browser
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--enable-unsafe-swiftshader", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--window-size=1280,900", f"--user-data-dir={png.parent / 'profile'}"):
        options.add_argument(flag)
    driver = selenium.webdriver.Chrome(service=Service(driver_path), options=options)
    try:
        driver.set_page_load_timeout(60)
        driver.get(f"file://{html}")
        deadline = time.monotonic() + wait_s
        while True:
            driver.save_screenshot(str(png))
            image = cv2.imread(str(png))
            canvases = driver.execute_script("return document.getElementsByTagName('canvas').length")
            if (canvases and model_pixels(image)[0] > 2000) or time.monotonic() > deadline:
                return image
            time.sleep(1.0)
    finally:
        driver.quit()


def test_a_headless_browser_shows_the_model(scene, tmp_path):
    _, path = scene
    image = screenshot(path, tmp_path / "shot.png")
    assert image.shape[1] == 1280 and image.shape[0] > 600
    orange, green = model_pixels(image)
    assert orange > 2000, f"only {orange} pixels of the model's colour"
    assert green > 500
    assert image.std() > 20  # not a blank or error page


def test_both_arms_are_drawn_in_meshcat_and_on_video(both_model, tmp_path):
    from drakehand.viz.overlay import SKELETON, model_skeleton, overlay_reconstructions

    study = syn.make_study(both_model, n_participants=1, tasks=("ball_pass",), duration=1.0, seed=2)
    rec = study.recordings[0]
    result = fit_two_stage(both_model, study.rig, {rec.name: rec.keypoints})
    meshcat = start_meshcat()
    participant = study.participants[0]
    with pytest.raises(ValueError, match="needs its true_scales and true_offsets"):
        show_reconstructions(both_model, [result], rec.name, truth=rec.coordinates, meshcat=meshcat)
    show_reconstructions(both_model, [result], rec.name, truth=rec.coordinates, meshcat=meshcat,
                         true_scales=participant.scales, true_offsets=participant.offsets)
    for side in ("r", "l"):  # both arms' segments and markers are in the scene
        assert meshcat.HasPath(f"/drake/markers/two_stage_0/index_tip_{side}")
    skeleton = model_skeleton(both_model)
    assert len(skeleton) == 2 * len(SKELETON) and ("sternum", "clavicle_l") in skeleton
    out = overlay_reconstructions(both_model, study.rig, "cam_1", [result], rec.name, tmp_path / "o.mp4",
                                  keypoints=rec.keypoints, png_frames=[0])
    image = cv2.imread(str(out["png"][0]))
    orange = (image[..., 2] > 200) & (image[..., 1] > 80) & (image[..., 1] < 190) & (image[..., 0] < 90)
    near = cv2.dilate(orange.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # every bone of each arm is drawn: the middle of each segment at least 16 px long (away from the
    # marker dots at its ends) between the fit's markers projected here is in the two-stage colour
    fit = result.recording(rec.name)
    uv = project_markers(both_model, study.rig.subset(["cam_1"]), fit.coordinates[:1], result.scales,
                         result.offsets, both_model.marker_names)[0][0]
    index = {n: i for i, n in enumerate(both_model.marker_names)}
    height, width = orange.shape
    for side in both_model.sides:
        pairs = [(both_model.marker_name(side, a), both_model.marker_name(side, b)) for a, b in SKELETON
                 if a != "sternum"]
        middles = [(uv[index[a]] + uv[index[b]]) / 2 for a, b in pairs
                   if np.linalg.norm(uv[index[a]] - uv[index[b]]) >= 16]
        assert len(middles) >= 15, side  # measured 18 (right) and 27 (left) in this view
        drawn = [0 <= x < width and 0 <= y < height and near[y, x]
                 for x, y in np.round(middles).astype(int)]
        assert all(drawn), (side, f"{sum(drawn)} of {len(drawn)} bones drawn")

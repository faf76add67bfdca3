"""The detector's own Python environment: MediaPipe 0.10.21, the last release whose wheel still has
``mediapipe.solutions`` and bundles the Holistic models (pose, hands, face: no download at run time
for model complexity 1; later releases have only the Tasks API, whose models are separate
downloads). It needs numpy < 2 and protobuf < 5, which drakehand's own environment does not have:
so it lives in a virtual environment of its own, created once from the package registry and then
used offline. The core install is never changed by it.

Location: ``DRAKEHAND_DETECTOR_ENV`` if set, else ``~/.cache/drakehand/detector-mediapipe-0.10.21``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

DETECTOR = "mediapipe==0.10.21"
# What its solutions import at run time, pinned where it matters (mediapipe's own metadata also asks
# for jax, sentencepiece, sounddevice and opencv-contrib, which the solutions never import).
RUNTIME = ("numpy==1.26.4", "opencv-python-headless==4.11.0.86", "protobuf==4.25.9", "absl-py>=2,<3",
           "attrs>=19.1", "flatbuffers>=2", "matplotlib>=3.7,<4")
STAMP = ".drakehand-detector"


def default_location() -> Path:
    """Where the detector's environment is kept unless told otherwise."""
    configured = os.environ.get("DRAKEHAND_DETECTOR_ENV")
    return Path(configured) if configured else Path.home() / ".cache" / "drakehand" / "detector-mediapipe-0.10.21"


def detector_python(location: str | Path | None = None, *, create: bool = True, log=print) -> Path:
    """The detector environment's Python, created (about 100 MB from the package registry, once)
    when missing and ``create``.

    Raises:
        RuntimeError: naming the environment and the failed step when it cannot be created, or is
            missing and ``create`` is False.
    """
    root = Path(location) if location is not None else default_location()
    python = root / "bin" / "python"
    wanted = "\n".join((DETECTOR, *RUNTIME))
    stamp = root / STAMP
    if python.exists() and stamp.exists() and stamp.read_text() == wanted:
        return python
    if not create:
        raise RuntimeError(f"{root}: no detector environment (create it with: drakehand detect --setup)")
    log(f"creating the detector environment in {root} ({DETECTOR}; once)")
    venv.EnvBuilder(with_pip=True, clear=True).create(root)
    steps = [[str(python), "-m", "pip", "install", "--quiet", *RUNTIME],
             [str(python), "-m", "pip", "install", "--quiet", "--no-deps", DETECTOR]]
    for step in steps:
        done = subprocess.run(step, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{root}: '{' '.join(step[3:])}' failed: {done.stderr.strip().splitlines()[-1:]}")
    check = subprocess.run([str(python), "-c", "import mediapipe as mp; mp.solutions.holistic.Holistic"],
                           capture_output=True, text=True)
    if check.returncode != 0:
        raise RuntimeError(f"{root}: mediapipe does not import: {check.stderr.strip().splitlines()[-1:]}")
    stamp.write_text(wanted)
    return python


if __name__ == "__main__":  # python -m drakehand.detect.environment [LOCATION]: create it now
    print(detector_python(sys.argv[1] if len(sys.argv) > 1 else None))

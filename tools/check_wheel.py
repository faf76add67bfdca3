"""What a user installs is the wheel: build it, check that it holds every subpackage, every data
file and every compiled extension of the source tree, install it (without extras) into a fresh
virtual environment outside the checkout, and run the command line from there: ``--help`` of every
(sub)command, ``python -m drakehand``, a short demo (both methods, without the optional extras: no
pyceres), and ``fit --solver ceres``, which without the ``ceres`` extra says how to install it.

Usage: python tools/check_wheel.py [--keep DIR]
Prints the wheel's contents and the time of each step; exits 1 on the first failure.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import venv
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "drakehand"
DATA_SUFFIXES = (".toml", ".sdf", ".osim")


def expected_files() -> set[str]:
    """Every module and data file of the package, as wheel paths."""
    out = set()
    for path in PACKAGE.rglob("*"):
        if "__pycache__" in path.parts or not path.is_file():
            continue
        if path.suffix == ".py" or path.suffix in DATA_SUFFIXES:
            out.add(path.relative_to(ROOT).as_posix())
    return out


def run(command: list[str], cwd: Path, env: dict, label: str, ok: tuple[int, ...] = (0,)) -> str:
    """Run `command`; any exit status outside `ok` fails the check with its output."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True)
    print(f"  {label:58} {time.perf_counter() - start:6.1f} s  exit {done.returncode}")
    if done.returncode not in ok:
        print(done.stdout[-2000:], done.stderr[-4000:], sep="\n", file=sys.stderr)
        raise SystemExit(f"check_wheel: '{label}' failed")
    return done.stdout


def subcommands(python: Path, cwd: Path, env: dict) -> list[list[str]]:
    """Every command path of the installed CLI (e.g. ["study", "run"]), read from its parser."""
    code = ("import argparse\nfrom drakehand.cli import build_parser\n"
            "def walk(p, prefix):\n"
            "    for a in p._actions:\n"
            "        if isinstance(a, argparse._SubParsersAction):\n"
            "            for name, sub in a.choices.items():\n"
            "                print(' '.join(prefix + [name]))\n"
            "                walk(sub, prefix + [name])\n"
            "walk(build_parser(), [])\n")
    return [line.split() for line in run([str(python), "-c", code], cwd, env, "list subcommands").split("\n")
            if line]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", help="work in this folder and keep it (default: a temporary one)")
    args = parser.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="drakehand-wheel-"))
    work.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"
    try:
        print(f"wheel check in {work}")
        dist = work / "dist"
        run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--wheel-dir", str(dist),
             str(ROOT)], work, env, "build the wheel")
        (wheel,) = dist.glob("drakehand-*.whl")
        names = set(zipfile.ZipFile(wheel).namelist())
        missing = sorted(expected_files() - names)
        for source in PACKAGE.rglob("*.pyx"):  # each compiled extension, built for this Python
            stem = source.relative_to(ROOT).with_suffix("").as_posix()
            if not any(n.startswith(stem + ".") and n.endswith(".so") for n in names):
                missing.append(f"{stem}.*.so (compiled from {source.name})")
        packages = sorted(n for n in names if n.endswith("/__init__.py"))
        data = sorted(n for n in names if n.endswith(DATA_SUFFIXES))
        print(f"  {wheel.name}: {len(names)} files, {len(packages)} packages, {len(data)} data files")
        for name in data:
            print(f"    {name}")
        if missing:
            raise SystemExit(f"check_wheel: the wheel lacks {len(missing)} file(s): {missing}")
        environment = work / "venv"
        if environment.exists():
            shutil.rmtree(environment)
        venv.create(environment, with_pip=True)
        python = environment / "bin" / "python"
        run([str(python), "-m", "pip", "install", "--quiet", str(wheel)], work, env,
            "install the wheel (no extras) into a fresh venv")
        location = run([str(python), "-c", "import drakehand; print(drakehand.__file__)"], work, env,
                       "import drakehand")
        if not Path(location.strip()).is_relative_to(environment):
            raise SystemExit(f"check_wheel: imported drakehand from {location.strip()}, not the venv")
        no_pyceres = "import importlib.util, sys; sys.exit(importlib.util.find_spec('pyceres') is not None)"
        run([str(python), "-c", no_pyceres], work, env, "no pyceres without the ceres extra")
        cli = environment / "bin" / "drakehand"
        run([str(cli), "--help"], work, env, "drakehand --help")
        run([str(cli), "--version"], work, env, "drakehand --version")
        run([str(python), "-m", "drakehand", "--help"], work, env, "python -m drakehand --help")
        for command in subcommands(python, work, env):
            run([str(cli), *command, "--help"], work, env, f"drakehand {' '.join(command)} --help")
        output = run([str(cli), "demo", "--participants", "1", "--tasks", "asl_b", "--duration", "3",
                      "--jobs", "1", "--out", str(work / "demo")], work, env, "drakehand demo (short)",
                     ok=(0, 3))  # 3: finished, with plausibility warnings in the summary
        if "report:" not in output or not (work / "demo" / "results" / "report.html").is_file():
            raise SystemExit(f"check_wheel: the demo wrote no report:\n{output}")
        ceres = [str(cli), "fit", "--solver", "ceres", "--calibration", "none.toml", "--unit", "m",
                 "--keypoints", "none.npz", "--out", str(work / "fit")]
        start = time.perf_counter()
        done = subprocess.run(ceres, cwd=work, env=env, capture_output=True, text=True)
        print(f"  {'drakehand fit --solver ceres (no extra): one line':58} {time.perf_counter() - start:6.1f} s  "
              f"exit {done.returncode}")
        one_line = done.stderr.strip() and "\n" not in done.stderr.strip()
        if done.returncode != 2 or not one_line or "pip install 'drakehand[ceres]'" not in done.stderr:
            raise SystemExit(f"check_wheel: fit --solver ceres without pyceres: exit {done.returncode}\n{done.stderr}")
        print("wheel check passed")
        return 0
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())

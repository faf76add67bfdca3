"""A results folder at a URL, worked on through a local mirror: the parts a step reads are copied
into a temporary folder, the step reads and writes there as in any local folder (atomically, as
always), and what it changed is written back when it ends.

Writing back deletes what the step deleted first, then uploads what it added or changed (by
content), ``reconstruction.json`` files last: a result on the store is only ever next to the
outputs it was written with, and a step killed mid-way leaves the store as it was before it or
with its deletions only. Each upload is one object, whole or absent. Two steps must not work on
the same part at once (the study's tasks never do: a participant's tasks run one after the other).
"""

from __future__ import annotations

import secrets
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

from drakehand.base.atomic_files import check_writable_folder
from drakehand.base.locations import content_key, is_url, location

LAST = "reconstruction.json"  # uploaded after everything else of its folder


class LocalMirror:
    """A local folder standing for the results folder ``url`` (``path``); ``pull`` copies parts of
    it in, ``push`` writes back what changed since."""

    def __init__(self, url: str, path: Path):
        self.url = url.rstrip("/")
        self.path = path
        self._remote = location(self.url)
        self._fs, self._root = self._remote.fs, self._remote.path.rstrip("/")
        self._pulled: dict[str, bytes] = {}  # relative path -> content digest when pulled

    def pull(self, parts: Sequence[str]) -> None:
        """Copy in the files under each part (a file or folder relative to the results folder, or
        a glob pattern such as ``*/tables.json``); local copies of files gone from the store go."""
        for part in parts:
            pattern = f"{self._root}/{part}" if part else self._root
            found = self._fs.glob(pattern) if any(c in part for c in "*?[") else [pattern]
            files = set()
            for name in found:
                if self._fs.exists(name):
                    files.update(copy_from_store(self._fs, name, self.path / name[len(self._root) + 1:]))
            for name in files:
                self._pulled[name[len(self._root) + 1:]] = content_key(self.path / name[len(self._root) + 1:])
            if not any(c in part for c in "*?[") and part:
                local = self.path / part
                stale = [p for p in (local.rglob("*") if local.is_dir() else [local]) if p.is_file()]
                for p in stale:
                    relative = p.relative_to(self.path).as_posix()
                    if f"{self._root}/{relative}" not in files:
                        p.unlink()
                        self._pulled.pop(relative, None)

    def push(self, parts: Sequence[str] = ("",)) -> None:
        """Write back what changed under each part (a file or folder, relative): deletions, then
        new and changed files, ``reconstruction.json`` last."""
        local = {p.relative_to(self.path).as_posix(): p for part in parts
                 for p in ((self.path / part).rglob("*") if (self.path / part).is_dir() else [self.path / part])
                 if p.is_file()}
        inside = [r for r in self._pulled if any(_under(r, part) for part in parts)]
        for relative in inside:
            if relative not in local:
                self._fs.rm_file(f"{self._root}/{relative}")
                del self._pulled[relative]
        changed = [r for r, p in local.items() if self._pulled.get(r) != content_key(p)]
        for relative in sorted(changed, key=lambda r: (r.endswith(LAST), r)):
            self._fs.put_file(str(local[relative]), f"{self._root}/{relative}")
            self._pulled[relative] = content_key(local[relative])


def copy_from_store(fs, name: str, destination: Path) -> list[str]:
    """The file ``name`` on the filesystem ``fs``, or every file under the folder ``name``, copied
    to ``destination`` (a folder's files at their relative paths); returns the names copied."""
    files = fs.find(name) if fs.isdir(name) else [name]
    for file in files:
        target = destination / file[len(name) + 1:] if file != name else destination
        target.parent.mkdir(parents=True, exist_ok=True)
        fs.get_file(file, str(target))
    return files


@contextmanager
def mirrored(out: str | Path, parts: Sequence[str] = ()) -> Iterator[Path]:
    """A local folder for the results folder ``out``: ``out`` itself when it is local; for a URL,
    a temporary folder with ``parts`` pulled in, whose changes are pushed back on leaving (also
    when the step raised: what it deleted or wrote stays consistent) and which is then removed."""
    if not is_url(str(out)):
        yield Path(out)
        return
    with mirror(str(out), parts) as m:
        yield m.path


@contextmanager
def mirror(url: str, parts: Sequence[str] = ()) -> Iterator[LocalMirror]:
    """``mirrored`` for a URL, with the ``LocalMirror`` itself to pull and push more on the way."""
    folder = Path(tempfile.mkdtemp(prefix="drakehand-mirror-"))
    try:
        m = LocalMirror(url, folder)
        m.pull(parts)
        try:
            yield m
        finally:
            m.push()
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def check_writable(out: str | Path) -> str | Path:
    """``check_writable_folder`` for a local folder; for a URL, that an object can be written and
    deleted there, before any work.

    Raises:
        ValueError: naming the folder or URL when it cannot be written.
    """
    if not is_url(str(out)):
        return check_writable_folder(out)
    remote = location(str(out))
    probe = f"{remote.path.rstrip('/')}/.drakehand-write-test-{secrets.token_hex(4)}"
    try:
        remote.fs.pipe_file(probe, b"")
        remote.fs.rm_file(probe)
    except Exception as error:  # noqa: BLE001 - each store raises its own kinds; all mean "cannot write"
        raise ValueError(f"{out}: output location is not writable ({type(error).__name__}: {error})") from None
    return str(out).rstrip("/")


def _under(relative: str, part: str) -> bool:
    return not part or relative == part or relative.startswith(part.rstrip("/") + "/")

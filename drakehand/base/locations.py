"""Where a study's files are: a local path, or a URL of any filesystem fsspec knows (``s3://``,
``gs://``, ``az://``, ``http(s)://``, ...) through universal-pathlib, the ``remote`` extra
(``pip install 'drakehand[remote]'`` plus the filesystem's own package, e.g. ``s3fs``).

Credentials and endpoints come from the filesystem's own configuration (for S3: the ``AWS_*``
environment variables or ``~/.aws``), in every process that reads or writes. Readers of single
files take a location as they take a path; folders of results are written locally and mirrored
(``drakehand.io.remote_folders``); a study's inputs are copied locally before they are read
(``drakehand.study.inputs``).
"""

from __future__ import annotations

import hashlib
import posixpath
import re
from pathlib import Path, PurePath

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")


def is_url(place: object) -> bool:
    """True for a URL other than ``file://`` (or a universal-pathlib path of one)."""
    if not isinstance(place, (str, PurePath)):
        protocol = getattr(place, "protocol", "")
        return bool(protocol) and protocol not in ("file", "local")
    return isinstance(place, str) and bool(_URL.match(place)) and not place.startswith("file://")


def location(place: object):
    """``place`` as a path object: a ``pathlib.Path`` for a local path (or ``file://`` URL), a
    ``upath.UPath`` for another URL, with ``.`` and ``..`` resolved.

    Raises:
        ValueError: for a URL without universal-pathlib installed (with how to install it).
    """
    if isinstance(place, PurePath):
        return Path(place)
    if not isinstance(place, str) and not is_url(place):
        return Path(place)
    text = str(place)
    if text.startswith("file://"):
        return Path(text[len("file://"):])
    if not is_url(text):
        return Path(text)
    try:
        from upath import UPath
    except ImportError:  # a missing extra: a bad input for this installation, refused like one
        raise ValueError(f"{text}: reading and writing URLs needs pip install 'drakehand[remote]'") from None
    protocol, rest = text.split("://", 1)
    return UPath(f"{protocol}://{_normalized(rest)}")


def joined(base, relative: str):
    """``relative`` (a path or a URL) against the folder ``base``: the location it names."""
    if is_url(relative) or PurePath(relative).is_absolute():
        return location(relative)
    if is_url(base):
        return location(f"{str(base).rstrip('/')}/{relative}")
    return Path(base) / relative


def content_key(place) -> bytes:
    """What identifies a file's content: SHA-256 of its bytes for a local file; for a URL, of the
    store's own identifier of the content (its ETag and size where it gives one, as S3 and GCS do,
    else fsspec's checksum of the file's metadata: a re-upload may then count as a change) read
    from its metadata without downloading it. A fixed marker for a file that is missing or
    unreadable (the run then records why it could not read it)."""
    h = hashlib.sha256()
    try:
        if is_url(place):
            h.update(_store_identity(place.fs, place.path, place.fs.info(place.path)))
        else:
            with open(place, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
    except OSError as error:
        h.update(f"unreadable:{type(error).__name__}".encode())
    return h.digest()


def folder_content_keys(folder) -> dict[str, bytes]:
    """``content_key`` of every file under a folder, by path relative to it (``/``-separated,
    sorted). At a URL from one listing of the folder, not a request per file."""
    if not is_url(folder):
        return {f.relative_to(folder).as_posix(): content_key(f) for f in sorted(Path(folder).rglob("*"))
                if f.is_file()}
    root = folder.path.rstrip("/")
    keys = {}
    for name, info in sorted(folder.fs.find(root, detail=True).items()):
        keys[name[len(root) + 1:]] = hashlib.sha256(_store_identity(folder.fs, name, info)).digest()
    return keys


def _store_identity(fs, name: str, info: dict) -> bytes:
    """A stored file's identifier of its content from its metadata ``info``: ETag (S3) or MD5
    (GCS) and size, else fsspec's checksum of the metadata."""
    etag = info.get("ETag") or info.get("etag") or info.get("md5Hash")
    return (f"{etag}:{info.get('size')}" if etag else str(fs.checksum(name))).encode()


def _normalized(rest: str) -> str:
    """``bucket/a/../b`` -> ``bucket/b``: what a URL's path names (stores do not resolve ``..``)."""
    head, _, path = rest.partition("/")
    return head + ("/" + posixpath.normpath(path).lstrip("/") if path and posixpath.normpath(path) != "." else "")


def check_output_apart(out: object, inputs: dict[str, object], written: tuple[str, ...] = ("",), *,
                       option: str = "--out") -> None:
    """Refuse an output folder that would mix with the inputs, before it is created: ``out`` equal
    to or inside an input folder (its results would be read as input by the next run), or an
    input inside one of the folders ``written`` below ``out`` (which runs write and clear; ``""``
    is ``out`` itself). ``inputs``: {what, e.g. "keypoints of recording 'P01_a'": path}. URLs are
    not compared.

    Raises:
        ValueError: ``"<option> <out>: ..."`` naming the input.
    """
    if is_url(out):
        return
    here = Path(out).resolve()
    for what, place in inputs.items():
        if is_url(place):
            continue
        path = Path(place).resolve()
        if path.is_dir() and (here == path or path in here.parents):
            raise ValueError(f"{option} {out}: is {'the' if here == path else 'inside the'} folder of the "
                             f"{what} ({place}); results written there would be read as input next time: "
                             "choose a folder outside the inputs")
        for sub in written:
            folder = here / sub if sub else here
            if path == folder or folder in path.parents:
                raise ValueError(f"{option} {out}: the {what} ({place}) is inside {folder}, where results "
                                 "are written and replaced: choose a folder that holds no inputs")

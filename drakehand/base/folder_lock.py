"""One owner per output folder: a lock file holding the owner's PID, host and start time.

``FolderLock(folder)`` is taken with ``with``: the file is created exclusively (open mode ``x``:
``O_CREAT | O_EXCL`` on local filesystems; at a URL the store's exclusive create, e.g. S3's
``If-None-Match: *`` through s3fs), so of two processes starting together exactly one gets it. A lock
whose owner ran on this host and is no longer alive is stale: it is taken over with a warning. A
lock held by a live process, or by any process on another host (whose liveness cannot be checked
from here), is refused with a ``FolderLocked`` naming the owner and the file to delete if that
owner is known to be gone. The lock is removed on exit, also after an exception or Ctrl-C, and
only while it is still this process's own.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
import warnings
from pathlib import Path

from drakehand.base.locations import is_url, location

LOCK_NAME = ".drakehand.lock"


class FolderLocked(ValueError):
    """The folder is in use by another live process (a bad input for this run: nothing was done)."""


class FolderLock:
    """Exclusive use of ``folder`` (created if missing) while inside ``with``."""

    def __init__(self, folder: str | Path, *, purpose: str = "a study"):
        self.path = location(folder) / LOCK_NAME  # (a URL's: a universal-pathlib path)
        self.purpose = purpose
        self._owner = {"pid": os.getpid(), "host": socket.gethostname(), "purpose": purpose,
                       "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}

    def __enter__(self) -> "FolderLock":
        if not is_url(self.path):  # (a store's folders need no making)
            self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):  # a stale lock removed, or a holder that left meanwhile: try again
            if self._create():
                return self
            owner = self._read_owner()
            if owner is None:  # vanished or half-written by a process that is creating it right now
                time.sleep(0.05)
                owner = self._read_owner()
                if owner is None:
                    continue
            if not _stale(owner):
                raise FolderLocked(
                    f"{self.path.parent}: in use by {owner.get('purpose', 'another run')} (pid {owner.get('pid')} "
                    f"on {owner.get('host')}, started {owner.get('started')}); wait for it to finish, or "
                    f"delete {self.path} if that process is gone")
            warnings.warn(f"{self.path.parent}: taking over the lock of pid {owner.get('pid')} on "
                          f"{owner.get('host')} (started {owner.get('started')}), which is no longer running",
                          stacklevel=2)
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass
        raise FolderLocked(f"{self.path.parent}: could not take the lock {self.path} (unreadable, or other runs keep "
                           "taking it); delete it if no run is using the folder")

    def __exit__(self, *exc) -> None:
        if self._read_owner() == self._owner:
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def _create(self) -> bool:
        try:
            with self.path.open("x") as f:  # (a store may refuse only when the file is committed, on close)
                json.dump(self._owner, f)
        except FileExistsError:
            return False
        return True

    def _read_owner(self) -> dict | None:
        try:
            owner = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return owner if isinstance(owner, dict) else None


def _stale(owner: dict) -> bool:
    """The owner ran on this host and its process is gone (another host's owner is never stale)."""
    if owner.get("host") != socket.gethostname() or not isinstance(owner.get("pid"), int):
        return False
    try:
        os.kill(owner["pid"], 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    except OSError as error:
        return error.errno == errno.ESRCH
    return False

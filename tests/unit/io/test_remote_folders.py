"""Writing a mirrored results folder back to its store (an fsspec memory filesystem): deletions
first, then new and changed files, each folder's reconstruction.json last; unchanged files are
not uploaded again."""

import secrets

import fsspec
import pytest

from drakehand.io.remote_folders import LocalMirror, mirror

pytest.importorskip("upath")


@pytest.fixture
def store():
    """A results folder on the memory filesystem: two participants' outputs."""
    fs = fsspec.filesystem("memory")
    root = f"/results-{secrets.token_hex(4)}"
    files = {"P01/two_stage/reconstruction.json": b"old result", "P01/two_stage/a.mot": b"old motion",
             "P01/two_stage/stale.trc": b"stale markers", "P01/two_stage/same.csv": b"unchanged",
             "P02/two_stage/reconstruction.json": b"other participant"}
    for relative, content in files.items():
        fs.pipe_file(f"{root}/{relative}", content)
    yield fs, root, files
    fs.rm(root, recursive=True)


def recorded(m: LocalMirror, root: str) -> list[tuple[str, str]]:
    """The store's writes and deletions through ``m``, in order, as (operation, relative path)."""
    calls = []
    fs = m._fs
    put_file, rm_file = fs.put_file, fs.rm_file

    class Recording:
        def __getattr__(self, name):
            return getattr(fs, name)

        def put_file(self, local, remote, *args, **kwargs):
            calls.append(("put", remote[len(root) + 1:]))
            return put_file(local, remote, *args, **kwargs)

        def rm_file(self, remote, *args, **kwargs):
            calls.append(("rm", remote[len(root) + 1:]))
            return rm_file(remote, *args, **kwargs)

    m._fs = Recording()
    return calls


def test_write_back_deletes_first_then_uploads_changes_with_the_result_last(store):
    fs, root, files = store
    with mirror(f"memory://{root}", ["P01"]) as m:
        calls = recorded(m, root)
        folder = m.path / "P01" / "two_stage"
        assert (folder / "a.mot").read_bytes() == b"old motion"  # pulled
        assert not (m.path / "P02").exists()  # only the parts asked for
        (folder / "stale.trc").unlink()
        (folder / "reconstruction.json").write_bytes(b"new result")
        (folder / "a.mot").write_bytes(b"new motion")
        (folder / "b_markers.trc").write_bytes(b"new markers")
        (m.path / "P01" / "end_to_end").mkdir()
        (m.path / "P01" / "end_to_end" / "reconstruction.json").write_bytes(b"second result")
        (m.path / "P01" / "end_to_end" / "z.mot").write_bytes(b"second motion")
    assert calls == [("rm", "P01/two_stage/stale.trc"),
                     ("put", "P01/end_to_end/z.mot"), ("put", "P01/two_stage/a.mot"),
                     ("put", "P01/two_stage/b_markers.trc"),
                     ("put", "P01/end_to_end/reconstruction.json"),
                     ("put", "P01/two_stage/reconstruction.json")]
    on_store = {name[len(root) + 1:]: fs.cat_file(name) for name in fs.find(root)}
    assert on_store == {"P01/two_stage/reconstruction.json": b"new result", "P01/two_stage/a.mot": b"new motion",
                        "P01/two_stage/b_markers.trc": b"new markers", "P01/two_stage/same.csv": b"unchanged",
                        "P01/end_to_end/reconstruction.json": b"second result",
                        "P01/end_to_end/z.mot": b"second motion",
                        "P02/two_stage/reconstruction.json": b"other participant"}


def test_a_step_that_raises_still_writes_back_what_it_did(store):
    fs, root, _ = store
    with pytest.raises(RuntimeError, match="killed"):
        with mirror(f"memory://{root}", ["P01/two_stage"]) as m:
            calls = recorded(m, root)
            (m.path / "P01" / "two_stage" / "stale.trc").unlink()
            (m.path / "P01" / "two_stage" / "reconstruction.json").write_bytes(b"new result")
            raise RuntimeError("killed")
    assert calls == [("rm", "P01/two_stage/stale.trc"), ("put", "P01/two_stage/reconstruction.json")]
    assert fs.cat_file(f"{root}/P01/two_stage/reconstruction.json") == b"new result"
    assert not fs.exists(f"{root}/P01/two_stage/stale.trc")

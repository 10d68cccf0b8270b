"""thrifty_core.outpaths.check_input_file: every kind of path a user may pass where a file is
read (a config, a demos file, a source) gets the file back or one line that says what it is."""

from __future__ import annotations

import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thrifty_core.errors import ThriftyError
from thrifty_core.outpaths import check_input_file

KINDS = [
    "file",
    "link to file",
    "folder",
    "link to folder",
    "missing",
    "broken link",
    "fifo",
    "missing parent",
]
WHY = {
    "folder": "a folder, not a file",
    "link to folder": "a folder, not a file",
    "missing": "no such file",
    "missing parent": "no such file",
    "broken link": "a broken link",
    "fifo": "not a regular file",
}


def make(kind: str, base, name: str):
    p = base / name
    if kind == "file":
        p.write_text("x")
    elif kind == "link to file":
        (base / f"{name}.target").write_text("x")
        p.symlink_to(base / f"{name}.target")
    elif kind == "folder":
        p.mkdir()
    elif kind == "link to folder":
        (base / f"{name}.d").mkdir()
        p.symlink_to(base / f"{name}.d")
    elif kind == "broken link":
        p.symlink_to(base / f"{name}.nowhere")
    elif kind == "fifo":
        os.mkfifo(p)
    elif kind == "missing parent":
        p = base / f"{name}.nodir" / name
    return p


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(KINDS),
    name=st.text(
        st.characters(categories=["L", "N"], include_characters="._- "), min_size=1, max_size=20
    ).filter(lambda n: n not in (".", "..")),
)
def test_every_kind_of_path_gets_the_file_or_one_line(tmp_path_factory, kind, name):
    base = tmp_path_factory.mktemp("in")
    p = make(kind, base, name)
    before = sorted(os.listdir(base))
    if kind in ("file", "link to file"):
        assert check_input_file(p, f"--src {p}") == p
    else:
        with pytest.raises(ThriftyError) as e:
            check_input_file(p, f"--src {p}")
        msg = str(e.value)
        assert msg == f"--src {p}: {WHY[kind]}" and "\n" not in msg
    assert sorted(os.listdir(base)) == before  # nothing made or removed

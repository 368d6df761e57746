"""Safe file output: checks before work, atomic replacement that keeps links and modes, nothing left on failure."""

from __future__ import annotations

import os
import stat

import pytest

from piml_casadi import ConfigError
from piml_casadi._io import atomic_path, atomic_write_text, check_output, same_file


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_replacing_a_symbolic_link_writes_through_it(tmp_path):
    (tmp_path / "real.txt").write_text("old")
    os.symlink("real.txt", tmp_path / "link.txt")
    atomic_write_text(tmp_path / "link.txt", "new")
    assert (tmp_path / "link.txt").is_symlink() and os.readlink(tmp_path / "link.txt") == "real.txt"
    assert (tmp_path / "real.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.txt", "real.txt"]  # no temporary left


def test_replacing_a_file_keeps_its_mode_and_a_new_file_gets_the_umask(tmp_path):
    private = tmp_path / "private.txt"
    private.write_text("old")
    os.chmod(private, 0o600)
    atomic_write_text(private, "new")
    assert private.read_text() == "new" and _mode(private) == 0o600
    umask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "fresh.txt", "x")
    finally:
        os.umask(umask)
    assert _mode(tmp_path / "fresh.txt") == 0o644  # what open() gives under umask 022, not mkstemp's 0600


def test_a_failing_writer_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "out.txt"
    out.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(out) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer failed")
    assert out.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]


@pytest.mark.parametrize("make_output", ["same", "hardlink", "symlink", "dotted"])
def test_check_output_refuses_an_input_under_any_name(tmp_path, make_output, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "in.npz").write_bytes(b"data")
    out = {"same": "in.npz", "dotted": "./sub/../in.npz"}.get(make_output, "other.npz")
    (tmp_path / "sub").mkdir()
    if make_output == "hardlink":
        os.link("in.npz", out)
    elif make_output == "symlink":
        os.symlink("in.npz", out)
    with pytest.raises(ConfigError, match="input"):
        check_output(out, inputs=["in.npz"], suffixes=(".npz",))
    assert (tmp_path / "in.npz").read_bytes() == b"data"


def test_check_output_extension_and_directory(tmp_path):
    assert check_output(tmp_path / "x.NPZ", suffixes=(".npz",)) == tmp_path / "x.NPZ"  # case is ignored
    with pytest.raises(ConfigError, match=r"\.npz"):
        check_output(tmp_path / "x.txt", suffixes=(".npz",))
    with pytest.raises(ConfigError, match="does not exist"):
        check_output(tmp_path / "missing" / "x.npz")
    with pytest.raises(ConfigError, match="directory"):
        check_output(tmp_path)
    assert not same_file(tmp_path / "a", tmp_path / "b")  # neither exists: not the same file

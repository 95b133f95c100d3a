"""Outputs appear whole or not at all, together where asked, with the modes the umask gives."""

from __future__ import annotations

import os
import stat

import pytest

from mapping.atomic import check_output_folder, check_outputs, replaced_atomically, replaced_together, staged_folder


@pytest.fixture
def umask_027():
    previous = os.umask(0o027)
    yield
    os.umask(previous)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_files_written_together_get_the_umask_modes_and_a_sidecar_moves_with_its_file(tmp_path, umask_027):
    (tmp_path / "b").mkdir()
    targets = [tmp_path / "a.txt", tmp_path / "b" / "c.txt"]
    with replaced_together(targets) as stand_ins:
        for stand_in in stand_ins:
            stand_in.write_text("new")
        (stand_ins[0].parent / "a.txt.prj").write_text("crs")  # what a writer may add beside its file
    assert [t.read_text() for t in targets] == ["new", "new"]
    assert (tmp_path / "a.txt.prj").read_text() == "crs"
    assert {mode(t) for t in targets} == {0o640}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "a.txt.prj", "b"]  # no staging folder left


def test_a_failure_in_the_last_write_leaves_every_target_as_it_was(tmp_path):
    targets = [tmp_path / "cloud.xyz", tmp_path / "T.txt", tmp_path / "conv.png"]
    targets[0].write_text("old cloud")
    with pytest.raises(OSError, match="disk full"):
        with replaced_together(targets) as stand_ins:
            stand_ins[0].write_text("new cloud")
            stand_ins[1].write_text("new transform")
            raise OSError("disk full")  # the plot's write
    assert targets[0].read_text() == "old cloud"
    assert not targets[1].exists() and not targets[2].exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cloud.xyz"]


def test_targets_that_cannot_be_written_are_refused_before_anything_is(tmp_path):
    (tmp_path / "folder").mkdir()
    with pytest.raises(IsADirectoryError, match="is a folder"):
        with replaced_together([tmp_path / "a.txt", tmp_path / "folder"]):
            pytest.fail("the block must not run")
    with pytest.raises(ValueError, match="same file"):
        with replaced_together([tmp_path / "a.txt", tmp_path / "." / "a.txt"]):
            pytest.fail("the block must not run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder"]
    check_outputs([tmp_path / "a.laz", None, tmp_path / "new" / "b.txt"])  # None: not asked for; new: to be made
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="file: is a file; expected a folder"):
        check_outputs([tmp_path / "file" / "a.laz"])


def test_a_single_replaced_file_gets_the_umask_mode(tmp_path, umask_027):
    with replaced_atomically(tmp_path / "x.bin") as tmp:
        tmp.write_bytes(b"x")
    assert mode(tmp_path / "x.bin") == 0o640


def test_an_output_folder_that_is_a_file_or_lies_under_one_is_named(tmp_path):
    check_output_folder(tmp_path / "new" / "deeper")  # missing is fine: it will be made
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="file: is a file; expected a folder"):
        check_output_folder(tmp_path / "file")
    with pytest.raises(NotADirectoryError, match="lies under .*file, a file"):
        check_output_folder(tmp_path / "file" / "sub")


def test_a_staged_folder_appears_whole_at_the_end_and_not_at_all_on_failure(tmp_path, umask_027):
    out = tmp_path / "new" / "out"
    with pytest.raises(OSError, match="disk full"):
        with staged_folder(out) as stage:
            (stage / "chunk_0000.laz").write_text("a")
            raise OSError("disk full")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # neither the folder, its parent, nor a staging folder
    with staged_folder(out) as stage:
        (stage / "chunk_0000.laz").write_text("a")
        (stage / "flight.json").write_text("{}")
        assert not out.exists()  # nothing shows until the block completes
    assert sorted(p.name for p in out.iterdir()) == ["chunk_0000.laz", "flight.json"]
    assert mode(out / "flight.json") == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new"] and sorted(p.name for p in out.parent.iterdir()) == [
        "out"
    ]


def test_a_staged_folder_into_an_existing_folder_adds_and_replaces_and_keeps_the_rest(tmp_path):
    (tmp_path / "keep.txt").write_text("keep")
    (tmp_path / "dem.tif").write_text("old")
    with pytest.raises(RuntimeError):
        with staged_folder(tmp_path) as stage:
            (stage / "dem.tif").write_text("half")
            raise RuntimeError("the mesh failed")
    assert (tmp_path / "dem.tif").read_text() == "old"
    with staged_folder(tmp_path) as stage:
        (stage / "dem.tif").write_text("new")
        (stage / "mesh.ply.prj").write_text("crs")
    assert {p.name: p.read_text() for p in tmp_path.iterdir()} == {
        "keep.txt": "keep",
        "dem.tif": "new",
        "mesh.ply.prj": "crs",
    }


def test_a_staged_folder_that_is_a_file_is_refused_before_anything_is_written(tmp_path):
    (tmp_path / "out").write_text("")
    with pytest.raises(NotADirectoryError, match="expected a folder"):
        with staged_folder(tmp_path / "out"):
            pytest.fail("the block must not run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_files_written_together_into_a_missing_folder_make_it_only_when_they_are_written(tmp_path):
    targets = [tmp_path / "plan" / "plan.json", tmp_path / "plan" / "plan.png"]
    with pytest.raises(OSError):
        with replaced_together(targets) as stand_ins:
            stand_ins[0].write_text("{}")
            raise OSError("the picture failed")
    assert list(tmp_path.iterdir()) == []
    with replaced_together(targets) as stand_ins:
        for stand_in in stand_ins:
            stand_in.write_text("x")
    assert sorted(p.name for p in (tmp_path / "plan").iterdir()) == ["plan.json", "plan.png"]

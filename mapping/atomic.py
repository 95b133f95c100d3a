"""Files that appear whole or not at all: write under a temporary name beside the target, then rename.

Libraries write one file with `replaced_atomically`; commands write their
outputs, one file or a set, with `replaced_together` or `staged_folder`.

Every file is created with mode 0o666 less the umask, as `open()` would, so
outputs get the permissions the user asked for (tempfile's 0o600 would not).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from pathlib import Path


@contextmanager
def replaced_atomically(path: os.PathLike | str) -> Iterator[Path]:
    """A fresh temporary path beside `path`, moved onto it with os.replace when the block completes.

    The temporary name keeps the suffix, so libraries that pick a format by
    suffix (laspy, open3d, rasterio) write the same format. On failure the
    temporary file is removed and `path` is untouched.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"the folder {str(folder)!r} for {path.name!r} does not exist")
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))  # mode 0o666 less the umask
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def staged_folder(folder: os.PathLike | str) -> Iterator[Path]:
    """An empty hidden folder whose files move into `folder` when the block completes: all of them, or none.

    The one way a command writes its outputs. The staging folder lies inside
    `folder` when that exists, else in its nearest existing ancestor, so the
    moves are renames on one file system and files a writer puts beside its
    own, such as a cloud's `.prj`, move too. `folder` (and its missing
    parents) is made only at the end; on failure the staging folder goes, and
    `folder` is as it was, or still absent.
    """
    folder = Path(folder)
    check_output_folder(folder)
    anchor = next(p for p in (folder, *folder.parents) if p.is_dir())
    stage = Path(tempfile.mkdtemp(dir=anchor, prefix=f".{folder.absolute().name or 'out'}.staging-"))
    try:
        yield stage
        folder.mkdir(parents=True, exist_ok=True)
        for staged in sorted(stage.iterdir()):
            os.replace(staged, folder / staged.name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


@contextmanager
def replaced_together(paths: Sequence[os.PathLike | str]) -> Iterator[list[Path]]:
    """Stand-ins for `paths`, moved onto them only when the block completes: all of them are written, or none.

    Each stand-in has its target's name, in a `staged_folder` of the target's
    folder, so what a writer puts beside it moves with it. The targets are
    checked before anything is written; missing folders are made at the end.
    """
    targets = [Path(p) for p in paths]
    check_outputs(targets)
    with ExitStack() as stack:
        stages = {
            folder: stack.enter_context(staged_folder(folder))
            for folder in dict.fromkeys(t.parent.absolute() for t in targets)
        }
        yield [stages[t.parent.absolute()] / t.name for t in targets]


def check_outputs(paths: Sequence[os.PathLike | str | None]) -> None:
    """Refuse, before any work, output files that could not be written: a folder, under a file, two the same.

    None stands for an output not asked for. Missing folders are fine: the writer makes them.
    """
    targets = [Path(p) for p in paths if p is not None]
    for target in targets:
        if target.is_dir():
            raise IsADirectoryError(f"{target}: is a folder, expected a file name")
        check_output_folder(target.parent)
    if len({t.absolute() for t in targets}) < len(targets):
        raise ValueError("two outputs name the same file: " + ", ".join(str(t) for t in targets))


def check_output_folder(path: os.PathLike | str) -> None:
    """Refuse, before any work, an output folder that is a file or lies under one; a missing folder is fine."""
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.exists():
            if not folder.is_dir():
                what = "is a file" if folder == path else f"lies under {folder}, a file"
                raise NotADirectoryError(f"{path}: {what}; expected a folder")
            return

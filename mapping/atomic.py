"""Files that appear whole or not at all: write under a temporary name beside the target, then rename.

Every file is created with mode 0o666 less the umask, as `open()` would, so
outputs get the permissions the user asked for (tempfile's 0o600 would not).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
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
def replaced_together(paths: Sequence[os.PathLike | str]) -> Iterator[list[Path]]:
    """Stand-ins for `paths`, moved onto them only when the block completes: all of them are written, or none.

    Each stand-in has its target's name, inside a hidden staging folder in the
    target's folder (same file system, so the moves are renames), so files a
    writer puts beside it, such as a cloud's `.prj`, move with it. The targets
    are checked before anything is written; on failure the staging folders go
    and every target is untouched.
    """
    targets = [Path(p) for p in paths]
    check_outputs(targets)
    for target in targets:
        if not target.parent.is_dir():
            raise FileNotFoundError(f"{target}: the folder {target.parent} does not exist")
    staging: dict[Path, Path] = {}
    try:
        for folder in dict.fromkeys(t.parent.absolute() for t in targets):
            staging[folder] = Path(tempfile.mkdtemp(dir=folder, prefix=".staging-"))
        yield [staging[t.parent.absolute()] / t.name for t in targets]
        for folder, stage in staging.items():
            for staged in sorted(stage.iterdir()):
                os.replace(staged, folder / staged.name)
    finally:
        for stage in staging.values():
            shutil.rmtree(stage, ignore_errors=True)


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

"""Output folders written whole or not at all: every command that writes a folder (export, remap,
report, synth) builds it beside its destination and swaps it in, so a failed or killed command
leaves the previous folder, never a half-written one and never none."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import tempfile
from pathlib import Path

from colmap_cd.errors import InputError

RENAME_EXCHANGE = 2  # renameat2(2)
AT_FDCWD = -100


def check_output_folder(out: Path, overwrite: bool) -> None:
    """An InputError when ``out`` holds something and ``overwrite`` is not set (an empty folder
    is no loss)."""
    out = Path(out)
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out} exists already (pass --overwrite to replace it)")


@contextlib.contextmanager
def folder_written_atomically(out: Path, overwrite: bool):
    """Yield a new temporary folder beside ``out`` to fill; when the block returns it takes
    ``out``'s place in one step, and the old folder is deleted after. When the block raises, the
    temporary folder is deleted and ``out`` is as it was."""
    out = Path(out)
    check_output_folder(out, overwrite)
    if not out.parent.is_dir():
        raise InputError("no such folder", path=out.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        if out.exists() or out.is_symlink():
            _exchange(tmp, out)  # tmp now holds the old folder
        else:
            os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _exchange(a: Path, b: Path) -> None:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); where the filesystem cannot,
    move ``b`` aside under a hidden name first (a crash between the two renames leaves it there)."""
    libc = ctypes.CDLL(None, use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is not None:
        if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
            return
        code = ctypes.get_errno()
        if code not in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP):
            raise OSError(code, os.strerror(code), str(b))
    aside = a.with_name(a.name + ".old")
    os.replace(b, aside)
    os.replace(a, b)
    os.replace(aside, a)

"""Atomic outputs: an export is written into a hidden temporary sibling of OUT and renamed onto
OUT at the end, so OUT is either the complete export or untouched (an existing OUT is replaced
only with ``force``)."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path
from typing import Iterator

from evade.errors import ConfigError


def check_target(out: Path, force: bool) -> None:
    """A usage error when ``out`` exists and ``force`` is not given."""
    if (out.exists() or out.is_symlink()) and not force:
        raise ConfigError(f"{out}: exists; give --force to replace it")


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


@contextlib.contextmanager
def atomic_path(out: Path, force: bool, directory: bool) -> Iterator[Path]:
    """Yield a temporary path beside ``out`` (a fresh directory when ``directory``); on success it
    replaces ``out``, on an error it is removed and ``out`` stays as it was."""
    out = Path(out)
    check_target(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    _remove(tmp)
    if directory:
        tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    old = out.with_name(f".{out.name}.old{os.getpid()}")
    if out.exists() or out.is_symlink():
        os.replace(out, old)
    os.replace(tmp, out)
    _remove(old)

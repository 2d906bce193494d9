"""Atomic file writes: a file is either its old content or its complete new content, never half.

Every writer of a lasting output (episode files, the manifest, dataset.json, checkpoints, risk
logs, study results) writes a temporary sibling ``<name>.tmp-<pid>``, flushes it to disk and
renames it over the target; a failure removes the temporary file. ``generate --resume`` and
``dataset check`` recognise leftovers of a killed write by :data:`TMP_MARK` in their names.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

TMP_MARK = ".tmp-"


def temporary_sibling(path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    return path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on leaving the block without an
    error it is fsync'ed and renamed onto ``path``, on an error it is removed."""
    tmp = temporary_sibling(path)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode())

"""Atomic file writes: a file is either its old content or its complete new content, never half.

Every writer of a lasting output (episode files, the manifest, dataset.json, checkpoints, risk
logs, study results) writes a temporary sibling ``<name>.tmp-<pid>``, flushes it to disk and
renames it over the target; a failure removes the temporary file. ``generate --resume`` and
``dataset check`` recognise leftovers of a killed write by :data:`TMP_MARK` in their names.
"""
from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from pathlib import Path

TMP_MARK = ".tmp-"


def temporary_sibling(path: str | os.PathLike[str], *, hidden: bool = False) -> Path:
    """``<name>.tmp-<pid>`` beside ``path``; ``hidden``: ``.<name>.tmp-<pid>``, which readers of a
    whole folder (pyarrow datasets, ``pandas.read_parquet(folder)``) skip."""
    path = Path(path)
    return path.with_name(f"{'.' if hidden else ''}{path.name}{TMP_MARK}{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, hidden: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s new content to; on leaving the block without an
    error it is fsync'ed and renamed onto ``path``, on an error it is removed. ``hidden``: through a
    hidden temporary name, for files that appear one by one in a folder others read while it
    fills (the risk log's parts)."""
    tmp = temporary_sibling(path, hidden=hidden)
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


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(directory: Path, what: str, shown: Path) -> None:
    """Create and remove a file in ``directory``: the only honest test (root ignores mode bits,
    read-only mounts do not show in them)."""
    probe = directory / f".risk-plugin-probe{TMP_MARK}{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        from risk_plugin.errors import UserError

        raise UserError(f"{what} {shown} cannot be written ({exc.strerror or exc})") from None


def check_output_dir(path: str | os.PathLike[str], *, what: str) -> Path:
    """Refuse, in one line and before any work, an output directory that cannot be made or written.
    Nothing is created: a directory that does not exist yet is checked at its nearest ancestor."""
    from risk_plugin.errors import UserError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{what} {path} exists and is not a directory")
    base = _nearest_existing(path.absolute())
    if not base.is_dir():
        raise UserError(f"{what} {path} is under {base}, which is a file")
    _probe(base, what, path)
    return path


def check_output_file(path: str | os.PathLike[str], *, what: str) -> Path:
    """Refuse, in one line and before any work, an output file that cannot be written: an existing
    directory at its path, a file where a parent directory should be, a read-only place."""
    from risk_plugin.errors import UserError

    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path} is a directory")
    check_output_dir(path.parent if str(path.parent) else Path("."), what=f"{what}'s folder")
    return path


def read_sidecar(directory: str | Path, name: str, block: Mapping[str, object], what: str) -> bytes:
    """The bytes of a file ``model.json`` names beside the weights (``what``: e.g. "a familiarity fit"),
    checked against the block's ``sha256`` when it has one; one UserError when it cannot be read or
    does not match."""
    import hashlib

    from risk_plugin.errors import UserError

    try:
        data = (Path(directory) / name).read_bytes()
    except OSError as exc:
        raise UserError(f"checkpoint {directory}: model.json names {what} but {name} cannot be read "
                        f"({exc.strerror or exc})") from None
    if block.get("sha256") not in (None, hashlib.sha256(data).hexdigest()):
        raise UserError(f"checkpoint {directory}: {name} does not match model.json's sha256 (files from "
                        f"different fits?)")
    return data

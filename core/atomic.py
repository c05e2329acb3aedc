"""Atomic writes: a file is written whole or not at all, and every path problem is one ``OutputError`` line.

Every writer of a user-named output goes through here (scenario files, reports, checkpoints, benchmark
tables). The data goes to a hidden temporary file beside the target, which is renamed over the target
once complete; on any failure (a folder where the file should be, a read-only folder, a full disk) the
temporary file is removed and the error names the path. A symlink is written through: its target is
replaced, the link stays. A target that is not a regular file (a device, a FIFO) is written in place, as a
rename over it would replace the device node.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError


def resolve_output(path: str | Path) -> Path:
    """The real file behind ``path`` (symlinks followed), with its folder created; OutputError if it cannot be a
    file (a folder, or a folder that cannot be created)."""
    path = Path(path)
    target = Path(os.path.realpath(path))
    if target.is_dir():
        raise OutputError(f"{path}: is a folder, expected a file name")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        above = next((p for p in target.parents if p.exists()), target.parent)
        raise OutputError(f"{path}: {above} is a file, not a folder") from None
    except OSError as err:
        raise OutputError(f"{path}: cannot create its folder {target.parent}: {err.strerror or err}") from None
    if not target.parent.is_dir():
        raise OutputError(f"{path}: {target.parent} is not a folder")
    return target


def check_writable(path: str | Path) -> Path:
    """resolve_output, and the folder accepts new files (for outputs a library writes itself, e.g. .rrd)."""
    target = resolve_output(path)
    if target.exists() and not target.is_file():
        return target  # a device or FIFO: written in place
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".probe")
    except OSError as err:
        raise OutputError(f"{path}: cannot write in {target.parent}: {err.strerror or err}") from None
    os.close(fd)
    os.unlink(tmp)
    return target


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write the whole output to; on success it replaces ``path`` (through a
    symlink), on failure it is removed. OSError inside becomes one OutputError line naming ``path``."""
    target = resolve_output(path)
    if target.exists() and not target.is_file():
        try:
            yield target  # a device or FIFO: no rename possible
        except OSError as err:
            raise OutputError(f"{path}: cannot write: {err.strerror or err}") from None
        return
    try:
        fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    except OSError as err:
        raise OutputError(f"{path}: cannot write in {target.parent}: {err.strerror or err}") from None
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        mode = target.stat().st_mode & 0o777 if target.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)  # mkstemp makes 0600; keep the permissions a plain open() would give
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write: {err.strerror or err}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: str | Path, data: str | bytes) -> None:
    """Write text (UTF-8) or bytes to ``path`` atomically."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask

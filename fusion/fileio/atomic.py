"""Atomic output: write to a temporary sibling, then rename, so a failure never leaves half a file.

Rules every output of the tool follows (docs/hardening.md):

- **Umask.** Files and folders get the permissions the user's umask gives (``mkstemp``/``mkdtemp`` alone
  would make them 0600/0700, unreadable by anyone else).
- **Leftovers.** A temporary sibling is named ``.NAME.PID.XXXXXXXX.tmp`` and a folder being replaced is first
  moved to ``.NAME.old-PID``. After a SIGKILL these stay behind; the next write into the same place removes
  those whose process is gone (:func:`clean_stale`), restores a ``.NAME.old-PID`` when the kill struck between
  the two renames (NAME itself missing), and logs each action on the ``fusion.fileio`` logger, which the CLI
  prints as ``note:`` lines.
- **Nothing the user gave is deleted.** :func:`atomic_directory` replaces an existing folder only when this
  tool wrote it: the folder holds :data:`MARKER`, which lists every file written, and nothing else was added
  since. A folder that holds one of the inputs (``protect``) is never replaced.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

log = logging.getLogger("fusion.fileio")

MARKER = ".fusion-output.json"
"""Written last into every folder :func:`atomic_directory` builds: ``{"tool": "fusion", "kind": ..., "files":
[...]}`` (every file's path relative to the folder). Its presence means "this tool wrote the folder"."""

_umask_lock = threading.Lock()


def _umask() -> int:
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _stale_pattern(name: str) -> re.Pattern:
    # .NAME.PID.XXXXXXXX.tmp (this version), .NAME.XXXXXXXX.tmp (earlier versions: no PID), .NAME.old-PID
    return re.compile(rf"^\.{re.escape(name)}\.(?:(?:(?P<pid>\d+)\.)?[^.]+\.tmp|old-(?P<oldpid>\d+))$")


def clean_stale(path: str | Path) -> list[str]:
    """Remove the leftovers of interrupted writes of ``path`` (a file or a folder) and say what was done.

    Leftovers are the siblings ``.NAME.*.tmp`` (files or folders) and ``.NAME.old-PID`` whose process is no
    longer running (a name without a PID comes from an earlier version and is always stale). When ``path``
    itself is missing and a stale ``.NAME.old-PID`` exists, the kill struck between moving the old folder away
    and moving the new one in: the old folder is renamed back instead of removed. Returns one line per action
    (also logged as a warning on ``fusion.fileio``).
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        return []
    pat = _stale_pattern(path.name)
    stale_tmp, stale_old = [], []
    for entry in parent.iterdir():
        m = pat.match(entry.name)
        if not m:
            continue
        pid = m.group("pid") or m.group("oldpid")
        if pid is not None and _pid_alive(int(pid)):
            continue
        (stale_old if m.group("oldpid") else stale_tmp).append(entry)
    notes = []
    if stale_old and not path.exists() and not path.is_symlink():
        keep = max(stale_old, key=lambda p: p.stat().st_mtime)
        os.replace(keep, path)
        stale_old.remove(keep)
        notes.append(f"restored {path} from {keep.name} (an earlier write was killed while replacing it)")
    for entry in sorted(stale_tmp + stale_old):
        _remove(entry)
        notes.append(f"removed {entry} (left by an interrupted write)")
    for n in notes:
        log.warning(n)
    return notes


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (same-directory temporary file, fsync, ``os.replace``); the file
    gets the umask's permissions; leftovers of an interrupted earlier write are removed first."""
    path = Path(path)
    with _named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        clean_stale(path)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            raise _renamed(exc, path) from None
        raise
    return path


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (as :func:`write_text_atomic`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


@contextlib.contextmanager
def _named(path: Path) -> Iterator[None]:
    """OS errors inside name ``path`` (what the user asked for), not a temporary sibling."""
    try:
        yield
    except FileExistsError:
        raise
    except OSError as exc:
        raise _renamed(exc, path) from None


def _renamed(exc: OSError, path: Path) -> OSError:
    if exc.errno is None:
        return exc
    return type(exc)(exc.errno, exc.strerror, str(path))


# ------------------------------------------------------------------------------------------ folders
def _is_within(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
    except ValueError:
        return False
    return True


def _listing(root: Path) -> set[str]:
    out = set()
    for dirpath, _, files in os.walk(root):
        for f in files:
            out.add(Path(dirpath, f).relative_to(root).as_posix())
    out.discard(MARKER)
    return out


def read_marker(path: str | Path) -> dict | None:
    """The marker of a folder this tool wrote, or ``None`` (no marker, or not one of ours)."""
    try:
        data = json.loads((Path(path) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and data.get("tool") == "fusion" else None


def check_replaceable(path: str | Path, force: bool = False, *, kind: str = "output",
                      protect: Iterable[str | Path] = (), legacy: Callable[[Path], bool] | None = None) -> None:
    """Raise :class:`FileExistsError` unless :func:`atomic_directory` may create or replace ``path``.

    Call it before long work starts (the same check runs again when the folder is written). The rules:
    a missing or empty folder is fine. An existing one needs ``force`` (``--force``), must not hold (or
    be) any of ``protect`` (the inputs), must have been written by this tool as the same ``kind`` of output
    (:data:`MARKER`; a dataset is never replaced by a run's output), or ``legacy`` returns True for folders
    written before markers existed, and must hold no file the tool did not write.
    """
    path = Path(path)
    target = path.resolve()
    for p in protect:
        if p is None:
            continue
        src = Path(p).resolve()
        if _is_within(src, target):
            what = "is" if src == target else "contains"
            raise FileExistsError(f"{path}: the output folder {what} the input {p}; choose another output folder")
    if not path.exists() and not path.is_symlink():
        return
    if not path.is_dir() or path.is_symlink():
        raise FileExistsError(f"{path} exists and is not a folder; remove it or choose another output folder")
    entries = [e for e in path.iterdir()]
    if not entries:
        return
    if not force:
        raise FileExistsError(f"{path} exists and is not empty (use --force to replace it)")
    marker = read_marker(path)
    if marker is None:
        if legacy is not None and legacy(path):
            return
        raise FileExistsError(f"{path}: not replaced: this folder was not written by fusion (no {MARKER}); "
                              "--force only replaces the tool's own outputs. Remove it yourself or choose another "
                              "output folder")
    if marker.get("kind") != kind:
        raise FileExistsError(f"{path}: not replaced: it holds fusion output of kind '{marker.get('kind')}' and this "
                              f"command writes kind '{kind}'; choose another output folder")
    extra = sorted(_listing(path) - set(marker.get("files", [])))
    if extra:
        shown = ", ".join(extra[:3]) + (f" and {len(extra) - 3} more" if len(extra) > 3 else "")
        raise FileExistsError(f"{path}: not replaced: it holds files fusion did not write ({shown}); move them "
                              "out or choose another output folder")


@contextlib.contextmanager
def atomic_directory(path: str | Path, *, overwrite: bool = False, kind: str = "output",
                     protect: Iterable[str | Path] = (), legacy: Callable[[Path], bool] | None = None,
                     ) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it into place only if the block succeeds.

    Without ``overwrite`` an existing non-empty directory is an error. With it, the directory is replaced
    only when :func:`check_replaceable` allows (this tool wrote it, nothing was added, it holds none of
    ``protect``); the old one is removed only after the new one is in place. :data:`MARKER` (``kind``, the
    list of files) is written last. Leftovers of an interrupted earlier write are cleaned first
    (:func:`clean_stale`). Folders get the umask's permissions.
    """
    path = Path(path)
    protect = list(protect)
    clean_stale(path)
    check_replaceable(path, overwrite, kind=kind, protect=protect, legacy=legacy)
    with _named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        from fusion import __version__

        marker = {"tool": "fusion", "version": __version__, "kind": kind, "files": sorted(_listing(tmp))}
        write_text_atomic(tmp / MARKER, json.dumps(marker, indent=1) + "\n")
        check_replaceable(path, overwrite, kind=kind, protect=protect, legacy=legacy)  # changed meanwhile?
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    try:
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
        os.replace(tmp, path)
    except OSError as exc:  # e.g. the parent became read-only: put the old folder back, drop the new one
        if old is not None and not path.exists():
            os.replace(old, path)
        shutil.rmtree(tmp, ignore_errors=True)
        raise _renamed(exc, path) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)

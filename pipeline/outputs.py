"""Output folders: what a command may replace, what it must never touch, and who may write into a run.

The rules every command follows:
- a folder a command creates carries :data:`MARKER` (which command wrote it, when, with which version);
- ``--out`` may not be ``/``, the home folder or the current folder; it may not be or contain an input, and with
  ``--overwrite`` it may not lie inside one either;
- ``--overwrite`` replaces a folder wholesale only when it carries the marker; in any other folder only the names
  the command itself writes are replaced and everything else is left alone;
- new output is built in a hidden sibling ``.NAME.<pid>.<token>.partial`` and swapped in when complete, so a
  failure keeps the previous result; what a killed process left (its PID is gone) is removed by the next command
  that writes there, and never counts as content;
- a run folder is locked (``fcntl.flock`` on :data:`LOCK` inside it) for the whole of a command that writes into
  it, so a second writer fails at once, naming the holder.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import os
import re
import secrets
import shutil
from pathlib import Path

from geometry.errors import InputError
from pipeline.io import atomic_write_json, default_mode

MARKER = ".vidnerf"
LOCK = ".vidnerf.lock"
# hidden leftovers of a process: staged folders, folders being replaced, atomic-write temporaries (a temporary may
# keep its format's suffix, ``.tmp.mp4``, for writers that choose the format by it)
LEFTOVER = re.compile(r"^\..+\.(?P<pid>\d+)\.[0-9a-z_]+\.(partial|old|tmp)(\.[0-9a-z]+)?$")
PREVIOUS = ".previous-run"  # an overwritten run, kept until the new one's first checkpoint (pipeline.train)
OWN_FILES = {MARKER, LOCK, PREVIOUS}


def vidnerf_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vidnerf")
    except PackageNotFoundError:
        return "unknown"


def write_marker(folder: Path, command: str) -> None:
    atomic_write_json(Path(folder) / MARKER, {
        "written_by": f"vidnerf {command}", "version": vidnerf_version(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    })


def owned(folder: Path) -> bool:
    """Whether ``folder`` was created by a vidnerf command (it carries the marker)."""
    return (Path(folder) / MARKER).is_file()


def leftover_token() -> str:
    """The ``<pid>.<token>`` part of a leftover's name: whose it is, and unique."""
    return f"{os.getpid()}.{secrets.token_hex(4)}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        pass
    return True


def is_leftover(path: Path, alive_too: bool = False) -> bool:
    """A hidden temporary of a vidnerf process; of a dead one unless ``alive_too``."""
    match = LEFTOVER.match(Path(path).name)
    return bool(match) and (alive_too or not _pid_alive(int(match["pid"])))


def remove_path(path: Path) -> None:
    """Remove a file, link or folder (a link is removed, never followed); absent is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def remove_leftovers(folder: Path) -> None:
    """Remove what killed processes left in ``folder`` (staged folders, temporaries)."""
    folder = Path(folder)
    if folder.is_dir():
        for entry in folder.iterdir():
            if is_leftover(entry):
                remove_path(entry)


def user_entries(folder: Path) -> list[Path]:
    """What ``folder`` holds besides vidnerf's own bookkeeping (marker, lock, leftovers of any process)."""
    return [e for e in Path(folder).iterdir() if e.name not in OWN_FILES and not is_leftover(e, alive_too=True)]


def _forbidden(resolved: Path) -> str | None:
    names = {Path("/"): "the root folder", Path.home().resolve(): "your home folder",
             Path.cwd().resolve(): "the current folder"}
    return names.get(resolved)


def _nearest_existing(path: Path) -> Path:
    path = path.absolute()
    while not path.exists():
        path = path.parent
    return path


def check_output_path(out: Path, overwrite: bool, inputs=(), flag: str = "--out") -> None:
    """Raise :class:`InputError` when ``out`` is a place no output may go (see the module rules); its content
    is not looked at."""
    out = Path(out)
    resolved = out.expanduser().resolve()
    what = _forbidden(resolved)
    if what:
        raise InputError(f"{flag} {out} is {what}; name a new folder for the output, e.g. {flag} {out / 'out'}")
    for source in inputs:
        if source is None:
            continue
        source_resolved = Path(source).expanduser().resolve()
        if resolved == source_resolved or resolved in source_resolved.parents:
            raise InputError(f"{flag} {out} is or contains the input {source}; write the output to another folder")
        if overwrite and source_resolved in resolved.parents:
            raise InputError(f"{flag} {out} lies inside the input {source}; --overwrite may not replace anything "
                             f"inside an input: choose a folder outside it")
    if out.exists() and not out.is_dir():
        raise InputError(f"{flag} {out} exists and is a file; choose a folder path")
    existing = _nearest_existing(out if out.exists() else out.parent)
    if not existing.is_dir():
        raise InputError(f"{flag} {out}: {existing} is a file, not a folder; choose another path")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{flag} {out}: cannot write in {existing} (permission denied); choose a writable folder")


def check_output(out: Path, overwrite: bool, inputs=(), flag: str = "--out") -> None:
    """Raise :class:`InputError` unless ``out`` may receive a command's output (see the module rules)."""
    check_output_path(out, overwrite, inputs, flag)
    out = Path(out)
    if out.is_dir() and not overwrite and user_entries(out):
        raise InputError(f"{flag} {out} exists and is not empty; pass --overwrite (replaces only what vidnerf "
                         f"wrote) or choose another folder")


def _replace_dir(new: Path, target: Path) -> None:
    """Put folder ``new`` at ``target``, which may exist: the old one is renamed away first, then removed."""
    if not target.exists():
        os.replace(new, target)
        return
    old = target.with_name(f".{target.name}.{leftover_token()}.old")
    os.replace(target, old)
    os.replace(new, target)
    shutil.rmtree(old, ignore_errors=True)


def swap_in(staged: Path, out: Path) -> None:
    """Move the finished ``staged`` folder to ``out``: wholesale when ``out`` is absent, ours or empty of user
    content; otherwise entry by entry, replacing only the names the command wrote (and no marker, so a later
    ``--overwrite`` still leaves the user's files alone)."""
    if not out.exists() or owned(out) or not user_entries(out):
        _replace_dir(staged, out)
        return
    for entry in staged.iterdir():
        if entry.name == MARKER:
            continue
        target = out / entry.name
        if entry.is_dir():
            if target.exists() and not target.is_dir():
                target.unlink()
            _replace_dir(entry, target)
        else:
            if target.is_dir():
                remove_path(target)
            os.replace(entry, target)
    shutil.rmtree(staged, ignore_errors=True)


@contextlib.contextmanager
def staged_output(out: Path, command: str, overwrite: bool = False, inputs=(), flag: str = "--out"):
    """Yield a hidden folder beside ``out`` to build the output in; on success it carries the marker and replaces
    ``out`` (:func:`swap_in`), on any error or signal it is removed and ``out`` is as it was."""
    out = Path(out)
    check_output(out, overwrite, inputs, flag)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out.parent)
    staged = out.with_name(f".{out.name}.{leftover_token()}.partial")
    try:
        staged.mkdir()
    except PermissionError:
        raise InputError(f"{flag} {out}: cannot write in {out.parent} (permission denied); choose a writable "
                         f"folder") from None
    os.chmod(staged, default_mode(directory=True))
    try:
        yield staged
        write_marker(staged, command)
        swap_in(staged, out)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise


@contextlib.contextmanager
def locked(folder: Path, command: str):
    """Hold the folder's lock for the block; a second holder gets :class:`InputError` naming the first's PID.
    Once held, what killed processes left in the folder is removed (nobody else can be writing there)."""
    folder = Path(folder)
    path = folder / LOCK
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, default_mode(directory=False))
    except PermissionError:
        raise InputError(f"{folder}: cannot write in it (permission denied); choose a writable folder") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise InputError(f"{folder} is in use by another vidnerf command ({holder}); wait for it to end or "
                         f"choose another folder") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"PID {os.getpid()}, vidnerf {command}\n".encode(), 0)
        remove_leftovers(folder)
        yield
    finally:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        os.close(fd)  # closing releases the lock; the file stays (removing it would race a waiting process)

"""Atomic writes: a temp file (or folder) beside the target, then a rename, so a crash never leaves half a result.
An output replaces only what this program could have written there, and never one of the command's inputs
(`check_output`); temp names carry the writer's pid, so a later run removes what a killed one left behind."""

from __future__ import annotations

import contextvars
import errno
import json
import os
import re
import shutil
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from runtime.core.errors import InputError

NAME_MAX = 255  # bytes in one path component (Linux and its file systems)
PATH_MAX = 4096  # bytes in a whole path, its terminating NUL included
KERNEL_FILE_SYSTEMS = ("/proc", "/sys")
_TEMP_NAME_BYTES = 160  # of the target's name kept in a temp name, so that `.name.<pid>.XXXXXXXX.old` fits NAME_MAX
_TEMP_SUFFIX_MAX = 16  # a longer suffix is dropped from a temp file's name
_FORMAT_FILE_MAX = 16 << 20  # bytes: a larger JSON file is not read to recognise a directory
_SWAP_TRIES = 64  # another writer can take the target's place between two renames; retry this often
_KINDS = ((stat.S_ISDIR, "directory"), (stat.S_ISREG, "regular file"), (stat.S_ISLNK, "symbolic link"),
          (stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"), (stat.S_ISBLK, "block device"),
          (stat.S_ISSOCK, "socket"))

# Targets that a command's --force lets atomic_dir replace whatever they hold (see replacing_allowed).
_FORCED: contextvars.ContextVar[tuple[str, ...]] = contextvars.ContextVar("startrack_forced_targets", default=())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _show(path) -> str:
    text = repr(os.fspath(path))
    return text if len(text) <= 80 else text[:60] + "...'"


def _kind(mode: int) -> str:
    return next((name for test, name in _KINDS if test(mode)), "special file")


# ---- paths as text ------------------------------------------------------------------------------------------

def check_path_text(path, field: str) -> str:
    """Refuse a path that no file system call should see: empty, holding a NUL byte, not UTF-8 (a lone
    surrogate), a name longer than NAME_MAX bytes or a path of PATH_MAX bytes or more. Returns it as a str."""
    text = os.fspath(path)
    if not isinstance(text, str):
        raise InputError(_show(text), field, "expected a path as text, got bytes")
    if text == "":
        raise InputError("''", field, "is empty; expected a path")
    if "\0" in text:
        raise InputError(_show(text), field, "holds a NUL byte")
    try:
        raw = text.encode("utf-8")
    except UnicodeEncodeError:
        raise InputError(_show(text), field, "is not valid UTF-8 (it holds a lone surrogate)") from None
    if len(raw) >= PATH_MAX:
        raise InputError(_show(text), field, f"is {len(raw)} bytes long; a path has at most {PATH_MAX - 1}")
    longest = max(raw.split(b"/"), key=len)
    if len(longest) > NAME_MAX:
        raise InputError(_show(text), field, f"holds a name of {len(longest)} bytes; a name has at most {NAME_MAX}")
    return text


def _target(path, field: str) -> Path:
    """The checks every output target gets, for any caller: sane text, a last component that names
    something, not on a kernel file system."""
    target = Path(check_path_text(path, field))
    if target.name in ("", ".", ".."):
        raise InputError(target, field, "does not end in a name (it is '.', '..' or '/')")
    real = os.path.realpath(target)
    for root in KERNEL_FILE_SYSTEMS:
        if real == root or real.startswith(root + "/"):
            raise InputError(target, field, f"lies under {root}, a kernel file system; choose a path on a disk")
    return target


def _lstat(path: Path, field: str):
    try:
        return os.lstat(path)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        raise InputError(path, field, f"cannot be examined: {e.strerror}") from None


def _check_parents(target: Path, field: str) -> None:
    """The nearest existing ancestor must be a directory (so that `--out notes.txt/x.json` is refused)."""
    for parent in Path(os.path.abspath(target)).parents:
        try:
            st = os.stat(parent)
        except (FileNotFoundError, NotADirectoryError):
            continue
        except OSError as e:
            raise InputError(target, field, f"cannot examine {parent}: {e.strerror}") from None
        if not stat.S_ISDIR(st.st_mode):
            raise InputError(target, field, f"lies under {parent}, which is a {_kind(st.st_mode)}, not a directory")
        return


def _make_parent(target: Path, field: str) -> None:
    _check_parents(target, field)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(target, field, f"cannot create its directory {target.parent}: {e.strerror}") from None


# ---- stale temp files of writers that are gone --------------------------------------------------------------

def _short_name(target: Path) -> str:
    name = target.name
    while len(os.fsencode(name)) > _TEMP_NAME_BYTES:
        name = name[:-1]
    return name


def _temp_prefix(target: Path) -> str:
    return f".{_short_name(target)}.{os.getpid()}."


def _file_suffix(target: Path, suffix: str) -> str:
    suffix = suffix or target.suffix
    return suffix if len(os.fsencode(suffix)) <= _TEMP_SUFFIX_MAX else ""


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # not a pid a writer can have: never touch it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def remove_stale_temps(target: str | Path, suffixes: Iterable[str] = ()) -> list[Path]:
    """Remove the temp files and folders of `target` whose writer (the pid in their name) is no longer
    running; a live writer's are never touched. Returns what was removed."""
    target = Path(target)
    ends = "|".join(re.escape(s) for s in sorted({".old", *suffixes}) if s)
    pattern = re.compile(rf"\.{re.escape(_short_name(target))}\.([0-9]+)\.[a-z0-9_]{{8}}(?:{ends})?")
    removed = []
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
        except OSError:
            continue  # not ours to fight over: it stays
        removed.append(Path(entry.path))
    return removed


# ---- file outputs -------------------------------------------------------------------------------------------

def _check_file_target(target: Path, field: str) -> None:
    """A file output replaces only a regular file, or a symbolic link (dangling, or to a regular file): the link
    itself is replaced by the new file, and the file it pointed to is left as it was."""
    st = _lstat(target, field)
    if st is None or stat.S_ISREG(st.st_mode):
        return
    if stat.S_ISLNK(st.st_mode):
        try:
            st = os.stat(target)
        except OSError:
            return  # a dangling link: the link itself is replaced
        if stat.S_ISREG(st.st_mode):
            return
        raise InputError(target, field, f"is a symbolic link to a {_kind(st.st_mode)}; only a regular file is replaced")
    if stat.S_ISDIR(st.st_mode):
        raise InputError(target, field, "is a directory; expected a file name")
    raise InputError(target, field, f"is a {_kind(st.st_mode)}; only a regular file is replaced")


@contextmanager
def atomic_path(target: str | Path, suffix: str = "", field: str = "output") -> Iterator[Path]:
    """Yield a temp path beside `target`; on success it is renamed onto `target`, on error removed.
    `target` may be absent or a regular file; anything else is refused with an InputError."""
    target = _target(target, field)
    _check_file_target(target, field)
    _make_parent(target, field)
    suffix = _file_suffix(target, suffix)
    remove_stale_temps(target, [suffix])
    try:
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(target), suffix=suffix, dir=target.parent)
    except OSError as e:
        raise InputError(target, field, f"cannot write in {target.parent}: {e.strerror}") from None
    tmp_path = Path(tmp)
    try:
        os.close(fd)
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; a result is an ordinary file
        yield tmp_path
        _check_file_target(target, field)  # once more: something else may have appeared there meanwhile
        os.replace(tmp_path, target)
    finally:
        if os.path.lexists(tmp_path):
            tmp_path.unlink()


def write_bytes_atomic(target: str | Path, data: bytes, field: str = "output") -> None:
    with atomic_path(target, field=field) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(target: str | Path, obj, indent: int | None = None, field: str = "output") -> None:
    write_bytes_atomic(target, json.dumps(obj, indent=indent).encode(), field=field)


# ---- directory outputs --------------------------------------------------------------------------------------

def _read_format(path: Path) -> str | None:
    """The "format" string of a JSON object file, or None (not a regular file, too big, not such JSON)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)  # a FIFO must not block us
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode) or st.st_size > _FORMAT_FILE_MAX:
            return None
        data = f.read(_FORMAT_FILE_MAX + 1)
    try:
        obj = json.loads(data)
    except (ValueError, RecursionError):
        return None
    fmt = obj.get("format") if isinstance(obj, dict) else None
    return fmt if isinstance(fmt, str) else None


def _family(fmt: str) -> str:
    return fmt.split("/")[0]


def _format_files(folder: Path) -> dict[str, str]:
    """Top-level JSON files that declare a format: name -> format family ("startrack.scene")."""
    found = {}
    try:
        names = sorted(e.name for e in os.scandir(folder) if e.name.endswith(".json"))
    except OSError:
        return found
    for name in names:
        fmt = _read_format(folder / name)
        if fmt is not None:
            found[name] = _family(fmt)
    return found


def holds_format(folder: str | Path, file_name: str, fmt: str) -> bool:
    """Whether `folder` holds `file_name` declaring a format of the same family as `fmt` (any version)."""
    found = _read_format(Path(folder) / file_name)
    return found is not None and _family(found) == _family(fmt)


def _is_empty_dir(path: Path) -> bool:
    try:
        with os.scandir(path) as it:
            return next(it, None) is None
    except OSError:
        return False


def _forced_key(target: Path) -> str:
    return os.path.join(os.path.realpath(target.parent), target.name)


@contextmanager
def replacing_allowed(target: str | Path) -> Iterator[None]:
    """Within the block, atomic_dir replaces whatever directory, file or link sits at `target` (what a
    command's --force asks for); FIFOs, devices and sockets stay refused."""
    token = _FORCED.set(_FORCED.get() + (_forced_key(Path(target)),))
    try:
        yield
    finally:
        _FORCED.reset(token)


def _replaceable_mode(target: Path, field: str) -> int | None:
    """The st_mode of what sits at a directory output (None: nothing); a FIFO, device or socket is never
    replaced, not even with force."""
    st = _lstat(target, field)
    if st is None:
        return None
    if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode) or stat.S_ISLNK(st.st_mode)):
        raise InputError(target, field, f"is a {_kind(st.st_mode)}; only a directory is replaced")
    return st.st_mode


def _check_dir_target(target: Path, field: str, force: bool, formats: dict[str, str] | None) -> None:
    """A directory output replaces an empty directory, or one holding a format file of the same family as the
    new one (`formats`; None before the new one exists: any format file), or with force any directory, file
    or link."""
    mode = _replaceable_mode(target, field)
    if mode is None:
        return
    if force:
        return
    if not stat.S_ISDIR(mode):
        raise InputError(target, field, f"is a {_kind(mode)}, not a directory; refusing to replace it")
    if _is_empty_dir(target):
        return
    old = _format_files(target)
    if (old if formats is None else any(old.get(name) == fam for name, fam in formats.items())):
        return
    held = "no JSON file that declares a format" if formats is None else \
        f"no {' or '.join(sorted(formats)) or 'file'} of the same format as the new output"
    raise InputError(target, field, f"is a directory this program did not write (it holds {held}); "
                                    "refusing to replace it")


@contextmanager
def atomic_dir(target: str | Path, field: str = "output", force: bool = False) -> Iterator[Path]:
    """Yield a temp folder beside `target`; on success it replaces `target` whole, on error it is removed.

    `target` may be absent, an empty directory, or an earlier output of the same kind: a directory with a
    top-level JSON file of the same name and format family as the new one (scene.json, manifest.json).
    force (or replacing_allowed) lets it replace any directory, file or link. When several writers finish
    together, the last rename wins and none fails."""
    target = _target(target, field)
    force = force or _forced_key(target) in _FORCED.get()
    for _ in range(_SWAP_TRIES):
        if _still_replaceable(target, field, force, None):
            break
    else:
        raise InputError(target, field, f"other writers kept replacing it; gave up after {_SWAP_TRIES} tries")
    _make_parent(target, field)
    remove_stale_temps(target)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(target), dir=target.parent))
    except OSError as e:
        raise InputError(target, field, f"cannot write in {target.parent}: {e.strerror}") from None
    trash: list[Path] = []
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700
        yield tmp
        _swap_in(tmp, target, field, force, trash)
    finally:
        for path in (tmp, *trash):
            if os.path.lexists(path):
                shutil.rmtree(path, ignore_errors=True)


def _swap_in(tmp: Path, target: Path, field: str, force: bool, trash: list[Path]) -> None:
    """Rename tmp onto target; what sits there is first renamed into a trash folder (removed by the caller).
    Another writer may take or fill the place between the two renames: then try again."""
    formats = _format_files(tmp)
    for _ in range(_SWAP_TRIES):
        try:
            os.replace(tmp, target)  # atomic where target is absent or an empty directory
            return
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                raise InputError(target, field, f"cannot be replaced: {e.strerror}") from None
        if not _still_replaceable(target, field, force, formats):
            continue  # another writer swapped it while it was examined: look again
        bin_ = Path(tempfile.mkdtemp(prefix=_temp_prefix(target), suffix=".old", dir=target.parent))
        trash.append(bin_)
        try:
            os.replace(target, bin_ / "old")
        except FileNotFoundError:
            pass  # another writer moved it away first
        except OSError as e:
            raise InputError(target, field, f"cannot be moved aside to be replaced: {e.strerror}") from None
    raise InputError(target, field, f"other writers kept replacing it; gave up after {_SWAP_TRIES} tries")


def _identity(path: Path, field: str) -> tuple[int, int] | None:
    st = _lstat(path, field)
    return None if st is None else (st.st_dev, st.st_ino)


def _still_replaceable(target: Path, field: str, force: bool, formats: dict[str, str] | None) -> bool:
    """_check_dir_target for a target that other writers may be swapping: True when it may be replaced, False when
    it changed while it was examined (look again), an InputError when it is refused and stayed the same."""
    before = _identity(target, field)
    try:
        _check_dir_target(target, field, force, formats)
    except InputError:
        if before is None or _identity(target, field) != before:
            return False
        raise
    return True


# ---- the shared check of a command's output path ------------------------------------------------------------

def _lies_within(path, container) -> bool:
    """`path` is `container` or lies inside it: by name once links are resolved, or by identity (a bind mount,
    a hard link)."""
    p, c = Path(os.path.realpath(path)), Path(os.path.realpath(container))
    if p == c or c in p.parents:
        return True
    try:
        cst = os.stat(c)
    except (OSError, ValueError):
        return False
    for q in (p, *p.parents):
        try:
            st = os.stat(q)
        except (OSError, ValueError):
            continue
        if (st.st_dev, st.st_ino) == (cst.st_dev, cst.st_ino):
            return True
    return False


def check_output(path, field: str, kind: str = "file", inputs: Iterable[tuple[str, object]] = (),
                 own: tuple[str, str] | None = None, force: bool = False, strict: bool = False) -> Path:
    """The one check of a command's output path, before any work is done. Returns it as a Path.

    kind "file": absent or a regular file (or a link to one), never a directory, FIFO, device or socket.
    kind "dir", replaced whole: absent, an empty directory, or one `own` = (file name, format) recognises as
    this command's earlier output; force replaces any other directory, file or link. strict (synth): an
    existing non-empty directory needs force even when recognised, and force replaces only a recognised one.
    kind "folder", written into, never replaced: absent or a directory (not a link to one: nothing is written
    through a link).
    inputs: (option, path) pairs of the same command; the output may neither be nor lie inside one, nor hold
    one. A command that rewrites its own input on purpose (train --resume) leaves that one out."""
    assert kind in ("file", "dir", "folder"), kind
    target = _target(path, field)
    _check_parents(target, field)
    if kind == "file":
        _check_file_target(target, field)
    elif kind == "folder":
        st = _lstat(target, field)
        if st is not None and not stat.S_ISDIR(st.st_mode):
            raise InputError(target, field, f"is a {_kind(st.st_mode)}; expected a directory to write into"
                             + (" (name that directory itself)" if stat.S_ISLNK(st.st_mode) else ""))
    else:
        _check_dir_output(target, field, own, force, strict)
    for option, value in inputs:
        if value is None:
            continue
        check_path_text(value, option)
        if _lies_within(target, value):
            where = "is" if os.path.realpath(target) == os.path.realpath(value) else "lies inside"
            raise InputError(target, field, f"{where} the input {option} {value}; refusing to overwrite an input")
        if kind != "folder" and _lies_within(value, target):
            raise InputError(target, field, f"holds the input {option} {value}; replacing it would destroy that input")
    return target


def _check_dir_output(target: Path, field: str, own: tuple[str, str] | None, force: bool, strict: bool) -> None:
    mode = _replaceable_mode(target, field)
    if mode is None:
        return
    if stat.S_ISDIR(mode) and _is_empty_dir(target):
        return
    recognised = stat.S_ISDIR(mode) and own is not None and holds_format(target, *own)
    what = f"a directory this command wrote (no {own[0]} of format {_family(own[1])})" if own else "empty"
    if strict:
        if not recognised:
            raise InputError(target, field, f"exists and is not {what}; refusing to replace it, even with --force")
        if not force:
            raise InputError(target, field, "already exists; pass --force to replace it")
        return
    if recognised or force:
        return
    if stat.S_ISDIR(mode):
        raise InputError(target, field, f"exists and is not {what}; pass --force to replace it")
    raise InputError(target, field, f"is a {_kind(mode)}, not a directory; pass --force to replace it")

"""The on-disk cache of etmpc_gym: one root, content keys, atomic writes and self-healing loads.

Two kinds of entries live here: JSON records, read and written by `cached_json` (the NMPC's estimated
constants under `constants/`, `etmpc_gym.mpc.constants.cached_constants`; the feedback tube's designs under
`ancillary/`, `etmpc_gym.mpc.ancillary.cached_ancillary`), and the compiled NLP solvers (`nlp/`, shared
libraries loaded as code, by `etmpc_gym.mpc.compiled`). Both go through this module:

- **Root.** `$ETMPC_GYM_CACHE`, default `~/.cache/etmpc_gym`. It is created with mode 0700; a root or
  section that is writable by every user is refused (`UnsafeCacheError`), since its libraries are loaded
  as code.
- **Keys.** `etmpc_gym.cache_keys`: `content_key(...)` is the sha256 of the canonical JSON of everything
  an entry depends on, and `model_content(model)` the whole content of a `pin.Model`, so that two URDFs
  with the same file name but one different mass never share an entry.
- **Writes.** `commit(tmp, path)` makes a finished temporary file (in the same folder) the entry: fsync,
  `os.replace`, then a sidecar `<entry>.integrity` with its size and sha256, written the same way. The
  two renames happen under an exclusive lock of the entry (`fcntl`), so a reader never sees an entry
  whose record is still to come. The record names its entry (the file name, which holds the content key),
  so that an entry moved under another key together with its record is refused as damaged.
- **Loads.** `verified(path)` checks the entry against its record before anything reads it. A missing
  record, a size or a checksum that differs (a truncated or damaged file) deletes the entry and its
  record and warns with `CacheWarning`: the caller rebuilds it. Nothing unverified is ever loaded. A check
  takes a shared lock, which a cache that cannot be written still allows: a read-only cache serves the
  entries it verifies, and what it lacks is built without being stored, with a warning.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import stat
import tempfile
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from etmpc_gym.errors import CacheWarning, EtmpcGymWarning

__all__ = [
    "INTEGRITY_SUFFIX",
    "CacheWarning",
    "EtmpcGymWarning",
    "UnsafeCacheError",
    "cache_root",
    "cached_json",
    "commit",
    "entry_lock",
    "remove_entry",
    "section",
    "verified",
    "write_atomic",
]

#: Suffix of the integrity record written beside every entry.
INTEGRITY_SUFFIX = ".integrity"
_DEFAULT_ROOT = "~/.cache/etmpc_gym"

_LOG = logging.getLogger(__name__)


class UnsafeCacheError(PermissionError):
    """The cache folder is writable by every user (its compiled solvers are loaded as code)."""


def _safe_dir(path: Path) -> Path:
    """Create `path` (mode 0700) if needed; refuse it if it is not a folder or is world-writable."""
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except FileExistsError:
        raise NotADirectoryError(f"the etmpc_gym cache {path} exists and is not a folder") from None
    if not path.is_dir():
        raise NotADirectoryError(f"the etmpc_gym cache {path} exists and is not a folder")
    mode = path.stat().st_mode
    if mode & stat.S_IWOTH:
        raise UnsafeCacheError(
            f"the etmpc_gym cache {path} is writable by every user (mode {stat.filemode(mode)}); its "
            f"compiled solvers are loaded as code: run `chmod o-w {path}` or point ETMPC_GYM_CACHE at a "
            "private folder"
        )
    return path


def cache_root() -> Path:
    """The cache root, `$ETMPC_GYM_CACHE` or `~/.cache/etmpc_gym`, created 0700 and checked.

    Raises:
        UnsafeCacheError: The root is writable by every user.
        NotADirectoryError: The root exists and is not a folder.
    """
    root = os.environ.get("ETMPC_GYM_CACHE") or _DEFAULT_ROOT
    return _safe_dir(Path(root).expanduser())


def section(name: str) -> Path:
    """The folder of one kind of entry under the root (`"constants"`, `"nlp"`), created 0700 and checked."""
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"cache section must be a plain folder name, got {name!r}")
    return _safe_dir(cache_root() / name)


def _record_path(path: Path) -> Path:
    return path.with_name(path.name + INTEGRITY_SUFFIX)


def _digest(path: Path) -> tuple[int, str]:
    sha = hashlib.sha256()
    size = 0
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            sha.update(block)
            size += len(block)
    return size, sha.hexdigest()


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a folder be fsynced
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def entry_lock(path: Path, shared: bool = False) -> Iterator[None]:
    """A lock of the entry `path` (a `<entry>.lock` file): exclusive for a commit, `shared` for a check.

    A shared lock works in a cache that cannot be written (a read-only file system or folder): it takes
    the existing lock file read-only, or, without one, no lock at all, since nothing can commit there.

    Raises:
        OSError: An exclusive lock in a cache that cannot be written.
    """
    try:
        import fcntl
    except ImportError:  # no advisory locks here: atomic renames still hold
        yield
        return
    lock = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        if not shared:
            raise
        try:
            fd = os.open(lock, os.O_RDONLY)
        except OSError:  # read-only and never locked: no writer can be committing it
            yield
            return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _replace_synced(tmp: Path, path: Path) -> None:
    with open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _write_record(path: Path, size: int, digest: str) -> None:
    record = _record_path(path)
    fd, tmp = tempfile.mkstemp(prefix=record.name, suffix=".tmp", dir=record.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            json.dump({"size": size, "sha256": digest, "entry": path.name}, handle)
        _replace_synced(Path(tmp), record)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def commit(tmp: Path, path: Path) -> Path:
    """Make the finished temporary file `tmp` (same folder as `path`) the entry `path`, with its record.

    If another process committed a valid entry meanwhile, that one is kept and `tmp` is deleted.

    Returns:
        `path`.
    """
    tmp, path = Path(tmp), Path(path)
    try:
        with entry_lock(path):
            if _matches(path):
                Path(tmp).unlink(missing_ok=True)
                return path
            size, digest = _digest(tmp)
            _replace_synced(tmp, path)
            _write_record(path, size, digest)
            _fsync_dir(path.parent)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_atomic(path: Path, data: bytes) -> Path:
    """Write `data` as the entry `path` (temporary file, fsync, rename, then its integrity record)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return commit(Path(tmp), path)


def _matches(path: Path) -> bool:
    return _problem(path) is None


def _problem(path: Path) -> str | None:
    """Why the entry `path` fails its record (`None` if it matches it)."""
    record_path = _record_path(path)
    try:
        record = json.loads(record_path.read_text())
        size, digest = int(record["size"]), str(record["sha256"])
        entry = record.get("entry", path.name)  # records written before they named their entry
    except FileNotFoundError:
        return "no integrity record"
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        return f"unreadable integrity record ({err})"
    if entry != path.name:  # an entry (with its record) of another key, moved under this one's name
        return f"its record is that of another entry, {entry!r}"
    try:
        actual = path.stat().st_size
    except OSError as err:
        return f"unreadable ({err})"
    if actual != size:
        return f"size {actual} bytes, its record says {size}"
    if _digest(path)[1] != digest:
        return "checksum differs from its record"
    return None


def remove_entry(path: Path) -> None:
    """Delete the entry `path` and its integrity record (missing files are fine)."""
    for file in (Path(path), _record_path(Path(path))):
        with contextlib.suppress(OSError):
            file.unlink()


def verified(path: Path, what: str = "cache entry", stacklevel: int = 2) -> bool:
    """Whether the entry `path` exists and matches its integrity record; a damaged one is deleted.

    Args:
        path: The entry.
        what: What it is, for the warning (e.g. "compiled solver").
        stacklevel: Passed to `warnings.warn` (2: the caller of `verified`).

    Returns:
        `True` if the entry may be read; `False` if it is missing or was damaged (and is now deleted,
        with a `CacheWarning`): rebuild it.
    """
    path = Path(path)
    if not path.exists():
        return False
    with entry_lock(path, shared=True):
        problem = _problem(path)
        if problem is None:
            return True
        remove_entry(path)
    warnings.warn(
        f"damaged {what} in the cache: {path} ({problem}); deleted, rebuilding it",
        CacheWarning,
        stacklevel=stacklevel + 1,
    )
    return False


def cached_json(
    path: Path | Callable[[], Path],
    what: str,
    header: Mapping[str, Any],
    field: str,
    decode: Callable[[Any], Any],
    compute: Callable[[], Any],
    encode: Callable[[Any], Any],
) -> Any:
    """Load a JSON entry `{**header, field: value}` from the cache, or compute the value and store it.

    The entry is read only after it matches its integrity record (`verified`); an entry that is damaged,
    unreadable, or stored under another `header` (format and key) is deleted and recomputed with a
    `CacheWarning`. The write is atomic (`write_atomic`); a failed write only warns. The warnings point
    at the caller of the function that calls this one.

    A cache that cannot be read or written (its folder cannot be created, a read-only or full file
    system) costs the caching only: the value is computed, with a `CacheWarning`.

    Args:
        path: The entry's file, or a function that returns it (creating its section of the cache).
        what: What the entry holds, for the messages ("constants", "ancillary design").
        header: The fields that must match on load (the format and the content key).
        field: The field that holds the value.
        decode: The stored value (JSON data) -> the object.
        compute: Called without arguments on a miss.
        encode: The object -> JSON data (no NaN).

    Returns:
        The cached or freshly computed object.
    """
    if callable(path):
        try:
            path = path()
        except UnsafeCacheError:
            raise  # a cache others can write is refused, not worked around
        except OSError as err:
            warnings.warn(
                f"the etmpc_gym cache cannot be used for the {what} ({err.strerror or err}): computing them "
                "without it",
                CacheWarning,
                stacklevel=3,
            )
            return compute()
    if verified(path, what, stacklevel=3):
        try:
            data = json.loads(path.read_text())
            if any(data.get(name) != value for name, value in header.items()):
                raise ValueError("format or key mismatch")
            value = decode(data[field])
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            remove_entry(path)
            warnings.warn(
                f"ignoring unreadable {what} cache {path} ({err}); recomputing", CacheWarning, stacklevel=3
            )
        else:
            _LOG.debug("%s loaded from %s", what, path)
            return value
    value = compute()
    record = {**header, field: encode(value)}
    try:
        write_atomic(path, json.dumps(record, indent=1, allow_nan=False).encode())
    except OSError as err:
        warnings.warn(f"could not write the {what} cache {path}: {err}", CacheWarning, stacklevel=3)
    else:
        _LOG.debug("%s stored in %s", what, path)
    return value

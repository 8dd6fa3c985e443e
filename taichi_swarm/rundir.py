"""A run owns its directory: exclusive creation and a lock held for the run's life.

- :func:`new_run_dir` makes a default directory ``ROOT/<stem>-<time>-<suffix>``
  with an exclusive ``mkdir`` (a random suffix, retried on a collision), so
  two runs started at the same moment never share one.
- :class:`RunLock` takes an exclusive ``flock`` on ``RUN_DIR/.lock`` and
  writes the holder's pid into it. The kernel drops the lock when the process
  ends, however it ends (SIGKILL included), so a stale lock never blocks a
  ``resume``; a live one makes a second run or a ``resume`` of the same
  directory fail with one line naming the holder's pid.
"""

from __future__ import annotations

import errno
import fcntl
import os
import secrets
import stat
from datetime import datetime
from pathlib import Path

from .config import ConfigError

LOCK_NAME = ".lock"


class RunLock:
    """An exclusive lock on a run directory (see the module docstring)."""

    def __init__(self, run_dir: Path, what: str, write_pid: bool = True):
        """Lock ``run_dir`` (ConfigError naming ``what`` if a live run holds it); with
        ``write_pid`` False the holder's pid is written only by :meth:`write_pid` (a
        command that may still refuse the directory writes nothing into it)."""
        self.path = Path(run_dir) / LOCK_NAME
        not_a_file = ConfigError(f"{what}: {self.path} is not a plain file of its own (a "
                                 "link, a folder or a device); a run's lock must be one: move "
                                 "it away")
        try:     # never through a link: the lock is truncated and written below
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW
                                           | os.O_NONBLOCK, 0o666)
        except OSError as exc:
            if exc.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EINVAL):
                raise not_a_file from None
            raise
        st = os.fstat(self._fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:     # (a hard link: another file)
            os.close(self._fd)
            self._fd = None
            raise not_a_file
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self._fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(self._fd)
            self._fd = None
            raise ConfigError(f"{what}: {run_dir} is in use by a running run (pid {holder})")
        self.created = False          # claim_run_dir: whether it made the directory
        if write_pid:
            self.write_pid()

    def write_pid(self) -> None:
        """Write this process's pid into the lock file it holds."""
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{os.getpid()}\n".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)        # drops the flock
            self._fd = None


def claim_run_dir(run_dir: Path) -> RunLock:
    """Create (or take an empty) run directory and lock it for a new run.

    Raises ConfigError when another live run holds it or it is not empty.
    """
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"--out: {run_dir} exists and is not a directory")
    enclosing_run(run_dir, "--out")
    created = not run_dir.exists()
    make_dir(run_dir, "--out")
    had_lock = (run_dir / LOCK_NAME).exists()
    lock = RunLock(run_dir, "--out", write_pid=False)
    if any(p.name != LOCK_NAME for p in run_dir.iterdir()):
        lock.release()
        if not had_lock:                  # leave the user's directory as it was
            (run_dir / LOCK_NAME).unlink(missing_ok=True)
        raise ConfigError(f"--out: {run_dir} exists and is not empty (choose a new run directory)")
    lock.write_pid()
    lock.created = created
    return lock


def make_dir(path: Path, what: str) -> None:
    """``path.mkdir(parents=True, exist_ok=True)``, its failure one line naming ``what``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what}: {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{what}: {path} cannot be made ({exc.strerror or exc})") from None


def enclosing_run(path: Path, what: str) -> None:
    """ConfigError when ``path`` lies inside a run directory (a folder with a config.toml
    and a manifest.json this package wrote): a run's directory holds that run's files
    alone."""
    import json

    for p in Path(path).resolve().parents:     # (.. and links resolved)
        man = p / "manifest.json"
        if not (man.is_file() and (p / "config.toml").is_file()):
            continue
        try:
            ours = json.loads(man.read_text()).get("package") == "taichi_swarm"
        except (OSError, ValueError, AttributeError):
            ours = False
        if ours:
            raise ConfigError(f"{what}: {path} is inside the run directory {p}; choose a "
                              "folder outside it")


def new_run_dir(root: Path, stem: str) -> Path:
    """A fresh, empty directory ``root/<stem>-<YYYYmmdd-HHMMSS>-<6 hex>`` (made here)."""
    root = Path(root)
    enclosing_run(root / stem, "--out")
    make_dir(root, "--out (the default run directories' folder)")
    for _ in range(100):
        name = f"{stem}-{datetime.now().strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
        try:
            (root / name).mkdir()
            return root / name
        except FileExistsError:
            continue
    raise ConfigError(f"--out: could not create a new run directory under {root}")


def abandon(out: "Path | None", lock: "RunLock | None", exc: BaseException) -> None:
    """A run that failed between claiming its directory and its loop: a directory with a
    manifest is marked failed (with the reason); one without is taken back (the files the
    run made, and the directory if it created it). Releases the lock."""
    from .io import read_json, write_json
    from .outputs import one_line

    if out is not None and (out / "manifest.json").is_file():
        try:
            man = read_json(out / "manifest.json")
            man.update(status="failed", message=one_line(exc))
            write_json(out / "manifest.json", man)
        except (OSError, ValueError):
            pass
    elif out is not None and lock is not None:        # stopped before the manifest:
        for name in ("config.toml", ".lock"):        # take back what it made
            try:
                (out / name).unlink()
            except OSError:
                pass
        if lock.created:
            try:
                out.rmdir()
            except OSError:
                pass
    if lock is not None:
        lock.release()

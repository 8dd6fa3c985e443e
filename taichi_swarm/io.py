"""Files of a run: atomic writes, the incremental CSV log, state and topology files.

Every file that is written whole (state, topology, manifest, config) goes to a
temporary file in the same folder first and is renamed into place, so a crash
never leaves a truncated file. CSV logs are appended one complete row per
``write`` and flushed, so an interrupted run leaves a parseable CSV.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator

import numpy as np

from .state import InitialState, state_from_arrays

STATE_KEYS = ("x", "v", "psi", "step")


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permissions of a new file under the user's umask (0644 for umask 022)."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_file(path: Path) -> Iterator[BinaryIO]:
    """A binary file handle whose contents replace ``path`` (a temporary file in the same
    folder, flushed, fsynced and renamed into place) only when the block ends without an
    exception; otherwise the temporary file is removed and ``path`` is untouched.
    Mode: the umask's."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and a rename (mode: the umask's)."""
    with atomic_file(path) as fh:
        fh.write(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def overwrite_in_place(path: Path, text: str) -> None:
    """Overwrite a file's bytes where they are (no new file: works on a full disk when
    ``text`` is not longer than the file). A last resort; not atomic."""
    with open(path, "r+b") as fh:
        fh.write(text.encode())
        fh.truncate()
        fh.flush()
        os.fsync(fh.fileno())


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def save_npz(path: Path, **arrays: Any) -> None:
    """An uncompressed .npz (what np.savez writes) to ``path`` atomically, streamed to the
    temporary file (no copy of the archive in memory). A value may be an array or a
    function that returns one: it is called when its turn comes and its array dropped
    once written, so a large state is held one array at a time. An exception from such a
    function leaves ``path`` untouched."""
    with atomic_file(path) as fh:
        with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, val in arrays.items():
                arr = np.asanyarray(val() if callable(val) else val)
                with zf.open(key + ".npy", "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, arr, allow_pickle=False)
                del arr


def save_state(path: Path, state: InitialState, **extra: Any) -> None:
    """State file: x (n,2), v (n,2), psi (n,) float64 by UAV id, step (int), plus extras."""
    save_npz(path, x=state.x, v=state.v, psi=state.psi, step=np.int64(state.step), **extra)


def finite_array(name: str, make: Callable[[], np.ndarray]) -> Callable[[], np.ndarray]:
    """For :func:`save_npz`: a function that returns ``make()``, or raises
    FloatingPointError naming ``name`` when that array is not finite."""
    def checked() -> np.ndarray:
        a = make()
        if not np.all(np.isfinite(a)):
            raise FloatingPointError(f"{name}: the state is not finite; not written")
        return a
    return checked


def load_state(path: str | Path, n: int | None = None, max_abs: float = 1e300,
               dim: int = 2) -> InitialState:
    """Read a state file; x (n, dim) is required, v and psi default to 0. A run started from
    a state file starts at step 0 (the file's own ``step`` is not used).

    Raises ValueError with a one-line message on a missing, corrupt or
    mismatched file.
    """
    path = Path(path)
    what = f"init: {path}"
    if not path.is_file():
        raise ValueError(f"{what}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError, OSError, ...
        raise ValueError(f"{what}: not a readable .npz state file ({type(exc).__name__})") from None
    if "x" not in data:
        raise ValueError(f"{what}: no array 'x' (n, {dim}) in the file")
    rows = data["x"].shape[0] if data["x"].ndim else 0
    # the checks of any given state: the arrays it may hold, none frozen, real finite
    # numbers of the right shapes, within max_abs; then its size
    st = state_from_arrays(data, rows, what, dim, max_abs)
    if n is not None and rows != n:
        raise ValueError(f"{what}: file has {rows} UAVs but n = {n} (set n = {rows})")
    return st


def read_json(path: Path, what: str = "") -> Any:
    """A JSON file; ValueError (one line naming the file) if missing or damaged."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{what or path}: no such file {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what or path}: {path} is damaged (not valid JSON: "
                         f"{str(exc).splitlines()[0]})") from None
    if path.name == "manifest.json" and not isinstance(data, dict):
        raise ValueError(f"{what or path}: {path} is damaged (not a JSON object)")
    return data


class CsvLog:
    """Append-only CSV with a fixed header; each row is written whole and flushed.

    A row that cannot be written completely (the disk is full) is cut off
    again, so the file always ends on a whole row; the error is raised.
    """

    def __init__(self, path: Path, columns: list[str]):
        self.path = Path(path)
        self.columns = list(columns)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._fh = open(self.path, "ab")
        self._whole = self._fh.tell()            # bytes up to the last whole row
        if new:
            self._write_line(self.columns)

    def _write_line(self, values: Iterable[Any]) -> None:
        line = csv_line([v if isinstance(v, str) else "" if v is None else str(v)
                         for v in values])
        try:
            self._fh.write(line.encode())
            self._fh.flush()
        except OSError:
            self._cut()
            raise
        self._whole = self._fh.tell()

    def _cut(self) -> None:
        """Drop a partly written row (best effort: the buffer may hold part of it)."""
        try:
            self._fh.close()
        except OSError:
            pass
        try:
            os.truncate(self.path, self._whole)
        except OSError:
            pass
        self._fh = open(self.path, "ab")

    def write(self, row: dict[str, Any]) -> None:
        """Write one row; its keys must be exactly the declared columns."""
        if len(row) != len(self.columns) or any(c not in row for c in self.columns):
            missing = [c for c in self.columns if c not in row]
            extra = [c for c in row if c not in self.columns]
            raise ValueError(f"{self.path.name}: row does not match the declared columns "
                             f"(missing {missing[:5]}, extra {extra[:5]})")
        self._write_line(_fmt(row[c]) for c in self.columns)

    def write_numbers(self, head: list[Any], numbers: np.ndarray, missing: str = "") -> None:
        """Write one row: the values ``head`` (any kind, as :meth:`write` formats them) and
        then the numbers of the array ``numbers`` (as float64, ``repr``; a NaN as
        ``missing``), without checking them against the declared columns."""
        cells = [_fmt(v) for v in head]
        cells += [repr(v) if v == v else missing for v in np.asarray(numbers, np.float64).tolist()]
        self._write_line(cells)

    def flush(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())

    def size(self) -> int:
        """Bytes written so far (complete rows only)."""
        return self._whole

    def close(self) -> None:
        if not self._fh.closed:
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError:
                self._cut()
            self._fh.close()


def csv_line(cells: list[str]) -> str:
    """One CSV line of ``cells``, as ``csv.writer(f, lineterminator="\\n")`` writes it
    (fields quoted only where they need it): joined with commas when no cell holds a comma,
    a quote or a line break and there are at least two (a lone empty cell is written
    quoted); the csv module otherwise."""
    line = ",".join(cells)
    if (len(cells) < 2 or '"' in line or "\n" in line or "\r" in line
            or line.count(",") != len(cells) - 1):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(cells)
        return buf.getvalue()
    return line + "\n"


def _fmt(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """A CSV log as columns: numeric columns as float64 arrays, others (``phase``) as str
    arrays. A last row without its line end (a run stopped while writing it; the logs
    write whole lines) is left out; ValueError
    (one line naming the file and line) for a short or long row before it, or a cell that
    is not a number in a column of numbers (a damaged file)."""
    with open(path, newline="") as fh:
        text = fh.read()
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return {}
    head = rows[0]
    body = rows[1:]
    if body and not text.endswith("\n"):
        body = body[:-1]          # a row without its line end: being written, or cut short
    for k, r in enumerate(body):
        if len(r) != len(head):
            raise ValueError(f"{path}: line {k + 2} has {len(r)} fields, the header "
                             f"{len(head)} (a damaged file)")
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(head):
        col = [r[j] for r in body]
        try:       # numbers; an empty cell (a removed UAV's yaw) is NaN
            out[name] = np.asarray([c if c != "" else "nan" for c in col], dtype=np.float64)
        except ValueError:
            bad = [k for k, c in enumerate(col) if c != "" and not _is_number(c)]
            if len(bad) < len(col) - col.count("") and body:     # numbers but for a few
                raise ValueError(f"{path}: line {bad[0] + 2}: {name} = {col[bad[0]][:40]!r} is "
                                 "not a number (a damaged file)") from None
            out[name] = np.asarray(col, dtype=str)
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True

"""Output layer: VTU frames + ParaView series index, diagnostics CSV, checkpoints, run info.

Plain functions and classes on numpy arrays; no Taichi import. Every file that a reader (ParaView,
a restart, a plotting script) may open while a run is going is written atomically: the content goes
to a temporary file in the same directory, is fsync'ed and then ``os.replace``'d over the target, so
a reader sees the old file or the new one, never a partial one, and a crash leaves at most a
``.<name>.*.tmp`` file behind (removed again when the failure is a Python exception).
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import os
import platform
import socket
import sys
import tempfile
import zipfile
import zlib
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import numpy as np

log = logging.getLogger("taichi_mps")

# Permissions of a normally created file (mkstemp makes 0600 files). Read once: os.umask can only be
# read by setting it, which is not thread-safe.
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_FILE_MODE = 0o666 & ~_UMASK


# ---------------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------------
def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (best effort; not every OS/file system allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path, suffix: Optional[str] = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a clean exit it replaces ``path`` atomically.

    For writers that want a file name rather than a file object (meshio, GGUI's ``save_image``).
    ``suffix`` is the temporary file's ending (default: ``path``'s own suffix, so writers that pick
    the format from the extension still work). On an exception the temporary file is removed and
    ``path`` is left as it was.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{suffix}", dir=directory)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp_path, _FILE_MODE)
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise
    _fsync_dir(directory)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same directory, fsync, os.replace)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> None:
    """Text version of :func:`atomic_write_bytes` (``\\n`` line endings on every OS)."""
    atomic_write_bytes(path, text.encode(encoding))


def _json_default(obj: Any):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _to_json(obj: Any, indent: Optional[int] = 2) -> str:
    return json.dumps(obj, indent=indent, default=_json_default, allow_nan=True)


# ---------------------------------------------------------------------------------------------
# Output folder
# ---------------------------------------------------------------------------------------------
def prepare_output_dir(path, restart: bool = False) -> Path:
    """Create the output folder (and its parents); never deletes or moves anything.

    What a run may do with a folder that already holds output is decided before this, by
    :mod:`taichi_mps.io.rundir` (the runner calls this with ``restart=True``). With ``restart=False``
    a folder that already holds files logs one warning. Raises ``NotADirectoryError`` when ``path`` is
    a file and ``PermissionError`` when the folder cannot be written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"output dir {path} exists and is not a folder")
    existed = path.is_dir()
    path.mkdir(parents=True, exist_ok=True)
    if not os.access(path, os.W_OK | os.X_OK):
        raise PermissionError(f"output dir {path} is not writable")
    if existed and not restart:
        n = sum(1 for _ in path.iterdir())
        if n:
            log.warning("output dir %s already holds %d entries; files this run writes are replaced, "
                        "others are left as they are", path, n)
    return path


# ---------------------------------------------------------------------------------------------
# VTU (ParaView) frames
# ---------------------------------------------------------------------------------------------
def _pad3(a: np.ndarray, what: str) -> np.ndarray:
    if a.ndim == 2 and a.shape[1] == 2:
        a = np.concatenate([a, np.zeros((a.shape[0], 1), dtype=a.dtype)], axis=1)
    elif not (a.ndim == 2 and a.shape[1] == 3):
        raise ValueError(f"{what}: expected shape (n, 2) or (n, 3), got {a.shape}")
    return a


def write_vtu(path, points, point_data: Optional[Mapping[str, np.ndarray]] = None,
              time: Optional[float] = None, compression: Optional[str] = "zlib") -> None:
    """Write a point cloud as a VTU file (one ``vertex`` cell per point), atomically.

    ``points`` is (n, 2) or (n, 3); 2D points get z = 0. Each ``point_data`` array is (n,) (scalar),
    (n, 2) (a 2D vector, padded to 3 components so ParaView treats it as a vector) or (n, k). Booleans
    are stored as uint8. ``time`` (optional) is stored as the ``TimeValue`` field data entry.
    """
    import meshio  # import here: meshio is slow to import and only needed for VTU output

    pts = np.asarray(points, dtype=np.float64)
    pts = _pad3(pts, "points")
    n = pts.shape[0]
    data: dict[str, np.ndarray] = {}
    for name, value in (point_data or {}).items():
        a = np.asarray(value)
        if a.shape[:1] != (n,):
            raise ValueError(f"point_data[{name!r}]: expected {n} values (one per point), got shape {a.shape}")
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        elif a.dtype.kind not in "fiu":
            raise ValueError(f"point_data[{name!r}]: unsupported dtype {a.dtype}")
        if a.ndim == 2 and a.shape[1] == 2:
            a = _pad3(a, f"point_data[{name!r}]")
        elif a.ndim > 2:
            raise ValueError(f"point_data[{name!r}]: expected shape (n,) or (n, k), got {a.shape}")
        data[name] = np.ascontiguousarray(a)
    cells = [("vertex", np.arange(n, dtype=np.int64).reshape(-1, 1))] if n else []
    mesh = meshio.Mesh(np.ascontiguousarray(pts), cells, point_data=data)
    with atomic_path(path, suffix=".vtu") as tmp:
        meshio.write(tmp, mesh, file_format="vtu", binary=True, compression=compression)
        if time is not None:  # meshio's VTU writer drops field data: add TimeValue ourselves
            _add_time_value(tmp, float(time))


def _add_time_value(path: Path, time: float) -> None:
    raw = path.read_bytes()
    tag = b"<UnstructuredGrid>"
    i = raw.find(tag)
    if i < 0:  # pragma: no cover - meshio changed its output
        log.warning("write_vtu: cannot add TimeValue to %s", path)
        return
    fd = (b'\n<FieldData>\n<DataArray type="Float64" Name="TimeValue" NumberOfTuples="1" format="ascii">'
          + repr(time).encode() + b"</DataArray>\n</FieldData>")
    i += len(tag)
    path.write_bytes(raw[:i] + fd + raw[i:])


class VtuSeries:
    """A ParaView ``.vtu.series`` index: ``{"file-series-version": "1.0", "files": [{name, time}]}``.

    An existing index at ``path`` is loaded. Times only increase within a run, so :meth:`add` first
    drops every entry at or after the new time (entries left by an earlier run in the same folder, or
    by the part of a run after the checkpoint it restarts from); :meth:`truncate_after` does the same
    explicitly on a restart. Every change rewrites the index atomically. Names are stored relative
    to the index's folder (what ParaView expects).
    """

    VERSION = "1.0"

    def __init__(self, path):
        self.path = Path(path)
        self.files: list[dict] = []
        if self.path.exists():
            self.files = self._load()

    def _load(self) -> list[dict]:
        try:
            doc = json.loads(self.path.read_text(encoding="utf-8"))
            files = doc["files"]
            out = [{"name": str(f["name"]), "time": float(f["time"])} for f in files]
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{self.path}: not a valid .vtu.series index ({exc})") from None
        out.sort(key=lambda f: f["time"])
        return out

    def _rel(self, name) -> str:
        p = Path(name)
        if p.is_absolute():
            try:
                p = Path(os.path.relpath(os.path.abspath(p), os.path.abspath(self.path.parent)))
            except ValueError:  # another drive on Windows
                pass
        return p.as_posix()

    def add(self, name, time: float) -> None:
        """Record ``name`` at ``time`` and rewrite the index. A relative ``name`` is relative to the
        index's folder (``"vtu/particles_000001.vtu"``); an absolute path is made relative to it."""
        time = float(time)
        rel = self._rel(name)
        self.files = [f for f in self.files if f["time"] < time and f["name"] != rel]
        self.files.append({"name": rel, "time": time})
        self.write()

    def truncate_after(self, time: float) -> int:
        """Drop the entries with time > ``time`` (restart); returns how many were dropped."""
        keep = [f for f in self.files if f["time"] <= float(time)]
        dropped = len(self.files) - len(keep)
        self.files = keep
        self.write()
        return dropped

    def clear(self) -> None:
        self.files = []
        self.write()

    def write(self) -> None:
        doc = {"file-series-version": self.VERSION, "files": self.files}
        atomic_write_text(self.path, _to_json(doc) + "\n")

    @property
    def times(self) -> list[float]:
        return [f["time"] for f in self.files]

    def __len__(self) -> int:
        return len(self.files)


# ---------------------------------------------------------------------------------------------
# Diagnostics CSV
# ---------------------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))  # shortest text that reads back to the same double
    return str(v)


class CsvLog:
    """Diagnostics CSV with a header row; one :meth:`append` per row, flushed at once.

    ``columns`` is the header. The time column (``time_column``; default ``'t'`` or ``'time'`` if
    present, else the first column) is what restarts cut on. Floats are written with ``repr``, so
    they read back bit for bit. Several rows may share a time (one row per cylinder).

    An existing file with the same header is continued. Times never decrease within a run, so a row
    appended before the last time in the file (or, for this object's first row, at or before it)
    first drops the rows from that time on: a fresh run in a reused folder starts the file again,
    a restart continues it from its checkpoint; :meth:`truncate_after` does it explicitly. An
    existing file with another header is replaced (with a warning). An incomplete last line (a
    crash in mid-write) is dropped.
    """

    def __init__(self, path, columns: Sequence[str], time_column: Optional[str] = None):
        self.path = Path(path)
        self.columns = [str(c) for c in columns]
        if len(set(self.columns)) != len(self.columns):
            raise ValueError(f"CsvLog {self.path}: duplicate column names in {self.columns}")
        if not self.columns:
            raise ValueError(f"CsvLog {self.path}: no columns")
        if time_column is None:
            time_column = next((c for c in ("t", "time") if c in self.columns), self.columns[0])
        if time_column not in self.columns:
            raise ValueError(f"CsvLog {self.path}: time column {time_column!r} is not one of {self.columns}")
        self.time_column = time_column
        self._ti = self.columns.index(time_column)
        self._colset = set(self.columns)
        self._last_t: Optional[float] = None
        self._keep_existing = True  # whether the rows already in the file are ours to continue
        self._appended = False  # whether this object has written a row yet
        self._f: Optional[io.TextIOBase] = None
        self._open()

    # -- file handling -----------------------------------------------------------------------
    def _header_line(self) -> str:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(self.columns)
        return buf.getvalue()

    def _open(self) -> None:
        needs_rewrite = True
        if self.path.exists():
            try:
                needs_rewrite = not self._scan()
            except (OSError, UnicodeDecodeError) as exc:
                log.warning("%s: cannot read the existing diagnostics file (%s); starting it again", self.path, exc)
                self._keep_existing = False
        if needs_rewrite:
            self._rewrite(lambda t: True)
        self._f = open(self.path, "a", encoding="utf-8", newline="")

    def _scan(self) -> bool:
        """Check an existing file: True when it can be appended to as it is."""
        with open(self.path, "r", encoding="utf-8", newline="") as f:
            header = f.readline()
            if header != self._header_line():
                if header.strip():
                    log.warning("%s: existing file has other columns; starting it again", self.path)
                self._last_t = None
                self._keep_existing = False
                return False
            self._keep_existing = True
            last_t, complete = None, True
            for line in f:
                if not line.endswith("\n"):
                    complete = False
                    break
                t = self._parse_time(line)
                if t is not None:
                    last_t = t if last_t is None else max(last_t, t)
            self._last_t = last_t
            return complete

    def _parse_time(self, line: str) -> Optional[float]:
        try:
            row = next(csv.reader([line]))
            t = float(row[self._ti])
        except (StopIteration, IndexError, ValueError):
            return None
        return None if math.isnan(t) else t

    def _rewrite(self, keep) -> int:
        """Rewrite the file atomically with the complete rows whose time passes ``keep``."""
        if self._f is not None:
            self._f.close()
            self._f = None
        lines = [self._header_line()]
        dropped = 0
        last_t = None
        if self.path.exists() and self._keep_existing:
            with open(self.path, "r", encoding="utf-8", newline="") as f:
                if f.readline() == self._header_line():
                    for line in f:
                        t = self._parse_time(line) if line.endswith("\n") else None
                        if t is not None and keep(t):
                            lines.append(line)
                            last_t = t if last_t is None else max(last_t, t)
                        else:
                            dropped += 1
        self._keep_existing = True
        atomic_write_text(self.path, "".join(lines))
        self._last_t = last_t
        return dropped

    # -- public ------------------------------------------------------------------------------
    def append(self, row: Mapping[str, Any], flush: bool = True) -> None:
        """Write one row (missing columns are left empty; unknown keys are an error) and flush it
        (``flush=False``: the caller calls :meth:`flush`, e.g. a row every step flushed at output times)."""
        unknown = [k for k in row if k not in self._colset]
        if unknown:
            raise ValueError(f"CsvLog {self.path}: unknown column(s) {unknown}; columns are {self.columns}")
        t = row.get(self.time_column)
        tf = None
        if t is not None:
            tf = float(t)
            last = self._last_t
            if last is not None and (tf < last or (not self._appended and tf <= last)):
                self._rewrite(lambda s: s < tf)
                self._f = open(self.path, "a", encoding="utf-8", newline="")
        if self._f is None:
            raise ValueError(f"CsvLog {self.path}: append after close()")
        csv.writer(self._f, lineterminator="\n").writerow([_fmt(row.get(c)) for c in self.columns])
        if flush:
            self._f.flush()
        self._appended = True
        if tf is not None and not math.isnan(tf):
            self._last_t = tf if self._last_t is None else max(self._last_t, tf)

    def truncate_after(self, t: float) -> int:
        """Keep the rows with time <= ``t`` (restart from a checkpoint at ``t``); returns rows dropped."""
        t = float(t)
        dropped = self._rewrite(lambda s: s <= t)
        self._f = open(self.path, "a", encoding="utf-8", newline="")
        return dropped

    def flush(self) -> None:
        if self._f is not None:
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "CsvLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # pragma: no cover - interpreter shutdown order
        with contextlib.suppress(Exception):
            self.close()


def read_csv(path) -> tuple[list[str], np.ndarray]:
    """Read a diagnostics CSV back: (columns, float array of shape (rows, columns); empty cells NaN)."""
    with open(path, "r", encoding="utf-8", newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return [], np.zeros((0, 0))
    cols = rows[0]
    data = np.full((len(rows) - 1, len(cols)), np.nan)
    for i, r in enumerate(rows[1:]):
        for j, v in enumerate(r[: len(cols)]):
            with contextlib.suppress(ValueError):
                data[i, j] = float(v)
    return cols, data


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------
CHECKPOINT_FORMAT = "taichi-mps-checkpoint"
CHECKPOINT_VERSION = 1
_META_KEY = "__checkpoint__"


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or not one of ours."""


def save_checkpoint(path, arrays: Mapping[str, np.ndarray], meta: Optional[Mapping[str, Any]] = None,
                    compress: bool = False) -> None:
    """Save ``arrays`` and the JSON-serialisable ``meta`` as one .npz file, atomically.

    The metadata sits in the entry ``__checkpoint__`` (a JSON string with the format name, version,
    the array names and ``meta``); array names must not start with ``__``.
    """
    arrays = {str(k): np.asarray(v) for k, v in arrays.items()}
    bad = [k for k in arrays if k.startswith("__")]
    if bad:
        raise ValueError(f"checkpoint array names may not start with '__': {bad}")
    objs = [k for k, v in arrays.items() if v.dtype.hasobject]
    if objs:
        raise ValueError(f"checkpoint arrays must be numeric, not objects: {objs}")
    doc = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
           "arrays": sorted(arrays), "meta": dict(meta or {})}
    try:
        text = _to_json(doc, indent=None)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"checkpoint meta must be JSON-serialisable: {exc}") from None
    entries = dict(arrays)
    entries[_META_KEY] = np.array(text)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **entries)


def load_checkpoint(path) -> tuple[dict[str, np.ndarray], dict]:
    """Load a checkpoint written by :func:`save_checkpoint`: ``(arrays, meta)``.

    Raises :class:`CheckpointError` naming the file when it is missing, not an .npz, not a
    taichi-mps checkpoint, from a newer format version, or incomplete.
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} is not a file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from None
    if magic != b"PK\x03\x04":
        what = "an empty file" if not magic else "not an .npz archive"
        raise CheckpointError(f"{path} is not a checkpoint ({what})")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):  # pragma: no cover - np.load on a .npy
                raise CheckpointError(f"{path} is not a checkpoint (a single .npy array, not an .npz)")
            names = list(z.files)
            if _META_KEY not in names:
                raise CheckpointError(f"{path} is not a taichi-mps checkpoint (no {_META_KEY} entry)")
            text = str(z[_META_KEY][()])
            arrays = {k: z[k] for k in names if k != _META_KEY}
    except CheckpointError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, zlib.error) as exc:
        raise CheckpointError(f"{path} is not a checkpoint (cannot read it as .npz: {exc})") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise CheckpointError(f"{path}: checkpoint metadata is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a taichi-mps checkpoint (format {doc.get('format') if isinstance(doc, dict) else doc!r})")
    version = doc.get("version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is newer than this "
                              f"program reads ({CHECKPOINT_VERSION})")
    missing = [k for k in doc.get("arrays", []) if k not in arrays]
    if missing:
        raise CheckpointError(f"{path}: checkpoint is incomplete, missing arrays {missing}")
    meta = doc.get("meta", {})
    return arrays, meta if isinstance(meta, dict) else {"meta": meta}


# ---------------------------------------------------------------------------------------------
# Run info
# ---------------------------------------------------------------------------------------------
def _version(dist: str) -> Optional[str]:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def run_info(extra: Optional[Mapping[str, Any]] = None) -> dict:
    """The dictionary :func:`write_run_info` writes."""
    try:
        from .. import __version__ as own_version  # type: ignore[attr-defined]
    except ImportError:
        own_version = _version("taichi-mps")
    info: dict[str, Any] = {
        "program": "taichi-mps",
        "program_version": own_version,
        "start_time": datetime.now(timezone.utc).astimezone().isoformat(timespec="seconds"),
        "command_line": list(sys.argv),
        "cwd": os.getcwd(),
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "pid": os.getpid(),
        "python_executable": sys.executable,
        "versions": {
            "python": platform.python_version(),
            "taichi": _version("taichi"),
            "numpy": np.__version__,
            "meshio": _version("meshio"),
            "pyyaml": _version("PyYAML"),
            "rich": _version("rich"),
        },
    }
    info.update(dict(extra or {}))
    return info


def write_run_info(path, extra: Optional[Mapping[str, Any]] = None) -> dict:
    """Write ``run_info.json``: versions, platform, host, command line, start time, plus ``extra``
    (arch, precision, threads, case digest, restart file, ...; ``extra`` wins on a clash).
    Returns the dictionary written."""
    info = run_info(extra)
    atomic_write_text(path, _to_json(info) + "\n")
    return info


__all__ = [
    "atomic_path", "atomic_write_bytes", "atomic_write_text", "prepare_output_dir",
    "write_vtu", "VtuSeries", "CsvLog", "read_csv",
    "CheckpointError", "save_checkpoint", "load_checkpoint", "run_info", "write_run_info",
]

"""Task datasets: a user's logged (x, y) samples of several tasks, in time order (docs/method.md,
"Task datasets").

A dataset holds n samples of the residual ``y = f_task(x) + w``:

- ``x`` (n, d) float, the features' input, 1 ≤ d ≤ :data:`MAX_INPUTS`;
- ``y`` (n, D) float, the learned outputs (one weight vector per output over a shared Φ),
  1 ≤ D ≤ :data:`MAX_OUTPUTS`;
- ``task`` (n,) int, the task id of each row; the rows of one task are one sequence in time
  order (its rows need not be contiguous in the file, their order is kept);
- optional ``t`` (n,) float, the time of each row (non-decreasing within a task);
- optional ``input_names`` (d,) and ``output_names`` (D,) strings.

Files: ``.npz`` with exactly those arrays (:func:`save_dataset` writes it atomically), or ``.csv``
with a header row, read by :func:`read_csv` given the input columns, the output columns and the
task column (a cell holding a JSON list, ``"[0.1, 2.0]"``, expands to several inputs). Every
problem is refused with a :class:`DatasetError` naming it: a NaN or infinite value, wrong shapes,
fewer than two tasks, a task of one sample, d or D out of range, a non-numeric CSV cell.

Public API: :class:`TaskDataset` (``.tasks()`` gives the ``[(X, Y, label)]`` list that
:func:`~metampc_drake.learning.training.meta_train` and :func:`~metampc_drake.learning.replay.replay`
take), :func:`make_dataset`, :func:`save_dataset`, :func:`load_dataset`, :func:`read_csv`.
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..files import NotARegularFile, open_regular, write_atomic

__all__ = ["MAX_INPUTS", "MAX_OUTPUTS", "FORMAT", "DatasetError", "TaskDataset", "make_dataset", "save_dataset",
           "load_dataset", "read_csv", "is_task_dataset"]

#: the largest input dimension d (the SoR basis' distances and the MPC's features stay cheap)
MAX_INPUTS = 32
#: the largest number of outputs D (one weight vector each over the shared Φ)
MAX_OUTPUTS = 6
#: the optional ``format`` entry of a task-dataset ``.npz``
FORMAT = "metampc_drake.task_dataset"
_KEYS = ("x", "y", "task", "t", "input_names", "output_names", "format")


class DatasetError(ValueError):
    """A dataset that cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class TaskDataset:
    """Validated samples of several tasks (module docstring); arrays are read-only copies."""

    x: np.ndarray
    y: np.ndarray
    task: np.ndarray
    t: np.ndarray | None
    input_names: tuple
    output_names: tuple
    source: str = ""

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def input_dim(self) -> int:
        return self.x.shape[1]

    @property
    def output_dim(self) -> int:
        return self.y.shape[1]

    @property
    def task_ids(self) -> list[int]:
        """The task ids in increasing order."""
        return [int(v) for v in np.unique(self.task)]

    def rows(self, task_id: int) -> np.ndarray:
        """Row indices of one task, in file (time) order."""
        return np.flatnonzero(self.task == task_id)

    def tasks(self) -> list[tuple[np.ndarray, np.ndarray, str]]:
        """``[(X (n_m, d), Y (n_m, D), "task <id>")]`` in increasing task id, rows in time order."""
        return [(self.x[r], self.y[r], f"task {k}") for k in self.task_ids for r in (self.rows(k),)]

    def select(self, task_ids) -> "TaskDataset":
        """The dataset of some of the tasks (ids must exist; at least two)."""
        ids = [int(k) for k in task_ids]
        missing = sorted(set(ids) - set(self.task_ids))
        if missing:
            raise DatasetError(f"{self.source or 'dataset'}: no task with id {missing[0]}")
        keep = np.isin(self.task, ids)
        return make_dataset(self.x[keep], self.y[keep], self.task[keep], None if self.t is None else self.t[keep],
                            self.input_names, self.output_names, source=self.source)

    def summary(self) -> str:
        sizes = [len(self.rows(k)) for k in self.task_ids]
        return (f"{len(sizes)} tasks, {self.n} samples ({min(sizes)}..{max(sizes)} per task), "
                f"{self.input_dim} inputs, {self.output_dim} outputs")


def _where(source):
    return f"{source}: " if source else ""


def _names(names, count, what, source):
    if names is None:
        return tuple(f"{what[0]}{i}" for i in range(count))
    names = [str(v) for v in np.asarray(names).reshape(-1)]
    if len(names) != count:
        raise DatasetError(f"{_where(source)}{what}_names has {len(names)} entries for {count} {what}s")
    return tuple(names)


def _float_array(a, key, source, ndim):
    try:
        arr = np.asarray(a)
        if arr.dtype.kind not in "fiub":
            raise TypeError
        arr = arr.astype(float)
    except (TypeError, ValueError):
        raise DatasetError(f"{_where(source)}'{key}' is not numeric") from None
    if arr.ndim == 1 and ndim == 2:
        arr = arr[:, None]
    if arr.ndim != ndim:
        raise DatasetError(f"{_where(source)}'{key}' must be {ndim}-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argwhere(bad)[0][0])
        raise DatasetError(f"{_where(source)}'{key}' has a NaN or infinite value (row {i})")
    return arr


def make_dataset(x, y, task, t=None, input_names=None, output_names=None, *, source: str = "") -> TaskDataset:
    """Validate arrays into a :class:`TaskDataset` (module docstring); ``y`` (n,) is one output."""
    x = _float_array(x, "x", source, 2)
    y = _float_array(y, "y", source, 2)
    n, d = x.shape
    D = y.shape[1]
    if y.shape[0] != n:
        raise DatasetError(f"{_where(source)}'x' has {n} rows but 'y' has {y.shape[0]}")
    if not 1 <= d <= MAX_INPUTS:
        raise DatasetError(f"{_where(source)}{d} inputs: d must be in 1..{MAX_INPUTS}")
    if not 1 <= D <= MAX_OUTPUTS:
        raise DatasetError(f"{_where(source)}{D} outputs: D must be in 1..{MAX_OUTPUTS}")
    task = np.asarray(task)
    if task.shape != (n,):
        raise DatasetError(f"{_where(source)}'task' must have shape ({n},), got {task.shape}")
    if task.dtype.kind == "f":
        if not (np.isfinite(task).all() and (task == np.round(task)).all()):
            raise DatasetError(f"{_where(source)}'task' must hold integer task ids")
    elif task.dtype.kind not in "iu":
        raise DatasetError(f"{_where(source)}'task' must hold integer task ids, got dtype {task.dtype}")
    task = task.astype(np.int64)
    ids, counts = np.unique(task, return_counts=True)
    if ids.size < 2:
        raise DatasetError(f"{_where(source)}one task only (id {int(ids[0]) if ids.size else '-'}): meta-learning "
                           "needs at least two")
    if (counts < 2).any():
        k = int(ids[np.argmax(counts < 2)])
        raise DatasetError(f"{_where(source)}task {k} has one sample: every task needs at least two")
    if t is not None:
        t = _float_array(t, "t", source, 1)
        if t.shape != (n,):
            raise DatasetError(f"{_where(source)}'t' must have shape ({n},), got {t.shape}")
        for k in ids:
            tk = t[task == k]
            if (np.diff(tk) < 0).any():
                raise DatasetError(f"{_where(source)}task {int(k)}: 't' decreases (rows must be in time order)")
    names_in = _names(input_names, d, "input", source)
    names_out = _names(output_names, D, "output", source)
    for a in (x, y, task) + ((t,) if t is not None else ()):
        a.setflags(write=False)
    return TaskDataset(x, y, task, t, names_in, names_out, str(source))


def save_dataset(ds: TaskDataset, path) -> Path:
    """Write ``ds`` as ``.npz`` atomically (a temporary file in the target folder, then a rename)."""
    arrays = {"format": np.array(FORMAT), "x": ds.x, "y": ds.y, "task": ds.task,
              "input_names": np.array(ds.input_names), "output_names": np.array(ds.output_names)}
    if ds.t is not None:
        arrays["t"] = ds.t
    return write_atomic(path, lambda f: np.savez(f, **arrays))


def is_task_dataset(path) -> bool:
    """True for an ``.npz`` holding ``x``, ``y`` and ``task`` (not the mountain-car or tire layouts)."""
    try:
        with open_regular(path) as f:
            if not zipfile.is_zipfile(f):
                return False
            f.seek(0)
            with np.load(f, allow_pickle=False) as z:
                return {"x", "y", "task"} <= set(z.files)
    except (OSError, ValueError, zipfile.BadZipFile):
        return False


def _open(path: Path, src: str):
    """``path`` opened for binary reading, a regular file only (a FIFO or device refused at once)."""
    try:
        return open_regular(path)
    except NotARegularFile as e:
        raise DatasetError(f"{src}: it is {e.strerror}") from None
    except OSError as e:
        raise DatasetError(f"{src}: cannot read: {e.strerror or e}") from None


def _load_npz(path: Path) -> TaskDataset:
    src = str(path)
    with _open(path, src) as f:
        if not zipfile.is_zipfile(f):
            raise DatasetError(f"{src}: not an .npz archive")
        f.seek(0)
        return _load_npz_file(f, src)


def _load_npz_file(f, src: str) -> TaskDataset:
    try:
        with np.load(f, allow_pickle=False) as z:
            files = set(z.files)
            missing = [k for k in ("x", "y", "task") if k not in files]
            if missing:
                fmt = str(z["format"]) if "format" in files else None
                raise DatasetError(f"{src}: no '{missing[0]}' array (a task dataset holds x, y and task"
                                   + (f"; this file is a {fmt!r} dataset)" if fmt else ")"))
            extra = sorted(files - set(_KEYS))
            if extra:
                raise DatasetError(f"{src}: unknown array '{extra[0]}' (expected {', '.join(_KEYS)})")
            if "format" in files and str(z["format"]) != FORMAT:
                raise DatasetError(f"{src}: format {str(z['format'])!r}, expected {FORMAT!r}")
            get = {k: z[k] for k in files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{src}: cannot read: {e}") from None
    return make_dataset(get["x"], get["y"], get["task"], get.get("t"), get.get("input_names"),
                        get.get("output_names"), source=src)


def _cell(text, row, col, src):
    try:
        return float(text)
    except ValueError:
        raise DatasetError(f"{src}: row {row}, column {col!r}: {text!r} is not a number") from None


def _expand(text, row, col, src):
    """A cell as a list of floats: a number, or a JSON list of numbers."""
    s = text.strip()
    if s.startswith("["):
        try:
            vals = json.loads(s)
        except json.JSONDecodeError:
            raise DatasetError(f"{src}: row {row}, column {col!r}: {text!r} is not a JSON list of numbers") from None
        if not isinstance(vals, list) or not vals or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise DatasetError(f"{src}: row {row}, column {col!r}: {text!r} is not a JSON list of numbers")
        return [float(v) for v in vals]
    return [_cell(s, row, col, src)]


def read_csv(path, inputs, outputs, task_column, time_column=None) -> TaskDataset:
    """A task dataset from a CSV file with a header row.

    ``inputs``, ``outputs``: column names (a list, or one comma-separated string); an input column
    whose cells hold JSON lists of k numbers gives k inputs named ``col[0]..col[k-1]``. The task
    column holds integer ids; ``time_column`` (optional) the times. Rows stay in file order.
    """
    path = Path(path)
    src = str(path)
    inputs, outputs = _columns(inputs), _columns(outputs)
    if not inputs or not outputs:
        raise DatasetError(f"{src}: give at least one input and one output column")
    try:
        with io.TextIOWrapper(_open(path, src), newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise DatasetError(f"{src}: empty CSV file")
            header = [h.strip() for h in header]
            wanted = inputs + outputs + [task_column] + ([time_column] if time_column else [])
            for col in wanted:
                if col not in header:
                    raise DatasetError(f"{src}: no column {col!r} (columns: {', '.join(header)})")
            index = {h: i for i, h in enumerate(header)}
            xs, ys, ts, times, widths = [], [], [], [], {}
            for r, cells in enumerate(reader, start=2):
                if not cells or all(not c.strip() for c in cells):
                    continue
                if len(cells) != len(header):
                    raise DatasetError(f"{src}: row {r} has {len(cells)} cells, the header {len(header)}")
                row_x = []
                for col in inputs:
                    vals = _expand(cells[index[col]], r, col, src)
                    if widths.setdefault(col, len(vals)) != len(vals):
                        raise DatasetError(f"{src}: row {r}, column {col!r}: {len(vals)} values, earlier rows "
                                           f"{widths[col]}")
                    row_x.extend(vals)
                xs.append(row_x)
                ys.append([_cell(cells[index[c]], r, c, src) for c in outputs])
                task = _cell(cells[index[task_column]], r, task_column, src)
                if task != round(task):
                    raise DatasetError(f"{src}: row {r}, column {task_column!r}: task id {task!r} is not an integer")
                ts.append(int(task))
                if time_column:
                    times.append(_cell(cells[index[time_column]], r, time_column, src))
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{src}: cannot read: {e}") from None
    if not xs:
        raise DatasetError(f"{src}: no data rows")
    names = [f"{c}[{i}]" if widths[c] > 1 else c for c in inputs for i in range(widths[c])]
    return make_dataset(np.array(xs), np.array(ys), np.array(ts), np.array(times) if time_column else None,
                        names, outputs, source=src)


def _columns(spec):
    if spec is None:
        return []
    if isinstance(spec, str):
        spec = spec.split(",")
    return [str(c).strip() for c in spec if str(c).strip()]


def load_dataset(path, *, inputs=None, outputs=None, task_column=None, time_column=None) -> TaskDataset:
    """A task dataset from ``.npz`` (the arrays of the module docstring) or ``.csv`` (needs
    ``inputs``, ``outputs``, ``task_column``); a :class:`DatasetError` names any problem."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if not path.is_file():
        raise DatasetError(f"{path}: not a regular file")
    if path.suffix.lower() == ".csv":
        if task_column is None:
            raise DatasetError(f"{path}: a CSV dataset needs the task column (--task-column)")
        return read_csv(path, inputs, outputs, task_column, time_column)
    return _load_npz(path)

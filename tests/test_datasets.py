"""Task datasets (learning/datasets.py): written and read back to the bit, CSV with JSON-list inputs
equal to the arrays they were written from, and every bad-data case refused with its reason named."""

import numpy as np
import pytest

from metampc_drake.learning.datasets import (MAX_INPUTS, MAX_OUTPUTS, DatasetError, load_dataset, make_dataset,
                                             save_dataset)


def _arrays(seed=0, n=30, d=3, D=2):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d))
    y = rng.normal(size=(n, D))
    task = np.repeat([3, 7, 11], n // 3)
    t = np.tile(np.arange(n // 3) * 0.1, 3)
    return x, y, task, t


def test_npz_round_trip(tmp_path):
    x, y, task, t = _arrays()
    ds = make_dataset(x, y, task, t, ["a", "b", "c"], ["f", "g"])
    path = save_dataset(ds, tmp_path / "sub" / "data.npz")
    back = load_dataset(path)
    for key in ("x", "y", "task", "t"):
        np.testing.assert_array_equal(getattr(back, key), getattr(ds, key))
    assert back.input_names == ("a", "b", "c") and back.output_names == ("f", "g")
    assert back.task_ids == [3, 7, 11]
    tasks = back.tasks()
    assert [lab for _, _, lab in tasks] == ["task 3", "task 7", "task 11"]
    np.testing.assert_array_equal(tasks[1][0], x[10:20])
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temporary file left


def test_interleaved_rows_keep_their_order():
    x, y, _, _ = _arrays(n=6, d=1, D=1)
    task = np.array([0, 1, 0, 1, 0, 1])
    X0, Y0, _ = make_dataset(x, y, task).tasks()[0]
    np.testing.assert_array_equal(X0, x[[0, 2, 4]])


def test_csv_with_json_list_inputs(tmp_path):
    x, y, task, t = _arrays(n=9, d=3, D=2)
    lines = ["time,task,v,q,F1,F2"]
    for i in range(9):
        r = [repr(float(v)) for v in (t[i], x[i, 0], x[i, 1], x[i, 2], y[i, 0], y[i, 1])]
        lines.append(f'{r[0]},{task[i]},{r[1]},"[{r[2]}, {r[3]}]",{r[4]},{r[5]}')
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    ds = load_dataset(path, inputs="v,q", outputs=["F1", "F2"], task_column="task", time_column="time")
    np.testing.assert_array_equal(ds.x, x)
    np.testing.assert_array_equal(ds.y, y)
    np.testing.assert_array_equal(ds.t, t)
    assert ds.input_names == ("v", "q[0]", "q[1]") and ds.output_names == ("F1", "F2")


def _bad_csv(tmp_path, body):
    path = tmp_path / "bad.csv"
    path.write_text("task,a,b\n" + body)
    return load_dataset(path, inputs="a", outputs="b", task_column="task")


@pytest.mark.parametrize("body, reason", [
    ("0,1,2\n0,x,3\n1,1,1\n1,2,2\n", "'x' is not a number"),
    ("0,1,2\n0,[1,3\n1,1,1\n1,2,2\n", "not a JSON list"),
    ("0.5,1,2\n0.5,1,3\n1,1,1\n1,2,2\n", "not an integer"),
    ("0,1,2\n0,1\n1,1,1\n1,2,2\n", "has 2 cells"),
    ("", "no data rows"),
])
def test_bad_csv_refused(tmp_path, body, reason):
    with pytest.raises(DatasetError, match=reason):
        _bad_csv(tmp_path, body)


def test_csv_missing_column(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("task,a\n0,1\n")
    with pytest.raises(DatasetError, match="no column 'b'"):
        load_dataset(path, inputs="a", outputs="b", task_column="task")


@pytest.mark.parametrize("case, reason", [
    ("nan_x", "'x' has a NaN"),
    ("inf_y", "'y' has a NaN or infinite"),
    ("rows", "'x' has 30 rows but 'y' has 29"),
    ("one_task", "one task only"),
    ("one_sample", "task 11 has one sample"),
    ("wide", f"d must be in 1..{MAX_INPUTS}"),
    ("outputs", f"D must be in 1..{MAX_OUTPUTS}"),
    ("task_float", "integer task ids"),
    ("task_shape", "'task' must have shape"),
    ("time_back", "'t' decreases"),
    ("names", "input_names has 2 entries"),
    ("text", "'x' is not numeric"),
])
def test_bad_arrays_refused(case, reason):
    x, y, task, t = _arrays()
    kw = {}
    if case == "nan_x":
        x[4, 1] = np.nan
    elif case == "inf_y":
        y[2, 0] = np.inf
    elif case == "rows":
        y = y[:-1]
    elif case == "one_task":
        task = np.zeros(30, dtype=int)
    elif case == "one_sample":
        task = task.copy()
        task[-1] = 12
        task[20:29] = 3
        task[29] = 11
    elif case == "wide":
        x = np.zeros((30, MAX_INPUTS + 1))
    elif case == "outputs":
        y = np.zeros((30, MAX_OUTPUTS + 1))
    elif case == "task_float":
        task = task + 0.5
    elif case == "task_shape":
        task = task[:-1]
    elif case == "time_back":
        t = t.copy()
        t[5] = -1.0
    elif case == "names":
        kw["input_names"] = ["a", "b"]
    elif case == "text":
        x = np.array([["a"] * 3] * 30)
    with pytest.raises(DatasetError, match=reason):
        make_dataset(x, y, task, t, **kw)


def test_npz_problems_named(tmp_path):
    x, y, task, _ = _arrays()
    p = tmp_path / "m.npz"
    np.savez(p, x=x, y=y)
    with pytest.raises(DatasetError, match="no 'task' array"):
        load_dataset(p)
    np.savez(p, x=x, y=y, task=task, extra=x)
    with pytest.raises(DatasetError, match="unknown array 'extra'"):
        load_dataset(p)
    q = tmp_path / "text.npz"
    q.write_text("hello")
    with pytest.raises(DatasetError, match="not an .npz archive"):
        load_dataset(q)
    with pytest.raises(DatasetError, match="no such file"):
        load_dataset(tmp_path / "missing.npz")
    # the package's own layouts are named, not misread
    from metampc_drake.data import data_path
    with pytest.raises(DatasetError, match="mountain_car_tasks"):
        load_dataset(data_path("mountain_car_tasks.npz"))

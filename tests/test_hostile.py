"""Hostile input, round two (issue 34): one test per case of the issue, numbered as there.

Nothing overwritten, nothing half-written, no hang, one exit-status contract everywhere: 0 done,
1 a bad input file, 2 a bad argument (before any work), 3 not what was asked, 4 a bug, 5 the
environment failed, 130 interrupted, 141 a broken pipe; one line on stderr.  Every input is built
in the test; the commands run in process through ``cli.main`` unless the case needs a real
process (signals, closed pipes, a file-size limit, FIFOs), and those are ``slow``.
"""

import errno
import hashlib
import json
import math
import os
import resource
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from metampc_drake.cli import data_path, main
from metampc_drake.data import SHIPPED

MC_CKPT = data_path(SHIPPED["mountain-car"]["mmpc"])
RACE_CKPT = {m: data_path(SHIPPED["race-car"][m]) for m in SHIPPED["race-car"]}
MC_DATA = data_path("mountain_car_tasks.npz")
TIRE_DATA = data_path("race_car_tire_tasks.npz")


def run(argv, capsys):
    """(exit status, stderr) of ``metampc ARGV`` in this process; its stdout in ``run.out``."""
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    run.out = captured.out
    return code, captured.err


def one_line(err, start="metampc"):
    return err.count("\n") == 1 and err.startswith(start) and "Traceback" not in err


def digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def listing(directory):
    return sorted(p.name for p in Path(directory).iterdir())


class Forbidden(Exception):
    pass


@pytest.fixture
def no_work(monkeypatch):
    """Any race, evaluation, mountain-car run, collection, training or benchmark fails the test."""
    from metampc_drake.bench import runner as bench
    from metampc_drake.experiments import evaluate as ev
    from metampc_drake.experiments import mountain_car as mc_exp
    from metampc_drake.experiments import race as race_exp
    from metampc_drake.experiments import tires
    from metampc_drake.learning import training

    def forbidden(*args, **kwargs):
        raise Forbidden("work started before the arguments were checked")

    for module, name in ((race_exp, "race"), (ev, "evaluate"), (mc_exp, "evaluate"), (mc_exp, "collect"),
                         (race_exp, "simulate_race"), (bench, "run_bench"), (tires, "collect_tire_data"),
                         (tires, "meta_train_tires"), (mc_exp, "elbo_landscape")):
        monkeypatch.setattr(module, name, forbidden)
    monkeypatch.setattr(training, "meta_train", forbidden)


def circle(half_width=0.15, radius=1.5, n=200):
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    r_in, r_out = radius - half_width, radius + half_width
    return {"X": (radius * c).tolist(), "Y": (radius * s).tolist(), "X_i": (r_in * c).tolist(),
            "Y_i": (r_in * s).tolist(), "X_o": (r_out * c).tolist(), "Y_o": (r_out * s).tolist()}


def write_track(path, **kw):
    path.write_text(json.dumps(circle(**kw)))
    return path


def real_process(argv, cwd, timeout=120, **kw):
    """``python -m metampc_drake ARGV`` as a foreground job would run it (Ctrl-C not ignored)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("METAMPC_DEBUG", None)
    env.update(kw.pop("env", {}))
    return subprocess.run([sys.executable, "-m", "metampc_drake", *map(str, argv)], cwd=cwd, env=env, text=True,
                          capture_output=kw.pop("capture_output", True), timeout=timeout, **kw)


def sigint_default():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


# ----------------------------------------------------------------------------- 1: outputs on inputs

def _case1(tmp):
    track = write_track(tmp / "t.json")
    ckpt = tmp / "c.pt"
    ckpt.write_bytes(RACE_CKPT["mmpc"].read_bytes())
    ev = tmp / "ev"
    ev.mkdir()
    os.link(track, tmp / "hard.json")
    (tmp / "link.png").symlink_to(track)
    (ev / "summary.json").write_text('{"methods": {}}')
    data = tmp / "d.npz"
    data.write_bytes(MC_DATA.read_bytes())
    return {"T": track, "C": ckpt, "EV": ev, "D": data, "H": tmp / "hard.json", "L": tmp / "link.png",
            "X": tmp / "x.png"}


OUTPUT_ON_INPUT = [
    (["race", "--track", "{T}", "--json", "{T}"], "--json {T}: is the input --track {T} (the same file)"),
    (["race", "--controller", "mmpc", "--checkpoint", "{C}", "--meshcat-html", "{C}"],
     "--meshcat-html {C}: is the input --checkpoint {C}"),
    (["race", "--json", "{X}", "--plot", "{X}"], "--json {X} and --plot {X} are the same file"),
    (["race", "--track", "{T}", "--json", "{H}"], "--json {H}: is the input --track {T}"),  # a hard link
    (["race", "--track", "{T}", "--plot", "{L}"], "--plot {L}: is the input --track {T}"),  # a symbolic link
    (["evaluate", "--out", "{EV}", "--json", "{EV}/config.json"], "--json {EV}/config.json and {EV}/config.json"),
    (["evaluate", "--out", "{EV}", "--json", "{EV}/results/seed_000000.json"], "is inside {EV}/results"),
    (["evaluate", "--out", "{EV}", "--set", "track={EV}/summary.json"], "is the input track {EV}/summary.json"),
    (["figures", "--out", "{EV}/f", "--evaluate-dir", "{EV}", "--json", "{EV}/summary.json"],
     "is the input --evaluate-dir {EV}/summary.json"),
    (["meta-train", "--data", "{D}", "--out", "{D}"], "--out {D}: is the input --data {D}"),
    (["elbo-landscape", "--data", "{D}", "--json", "{D}"], "--json {D}: is the input --data {D}"),
    (["collect", "--out", "{X}.npz", "--json", "{X}.npz"], "are the same file"),
    (["mountain-car", "--checkpoint", "{C}", "--json", "{C}"], "is the input --checkpoint {C}"),
    (["meta-test", "--checkpoint", "{C}", "--data", "{D}", "--plot", "{D}.png", "--json", "{D}.png"],
     "are the same file"),
    (["meta-test", "--checkpoint", "{C}", "--data", "{D}", "--json", "{C}"], "is the input --checkpoint {C}"),
]


@pytest.mark.parametrize("argv, needle", OUTPUT_ON_INPUT)
def test_01_an_output_that_is_an_input_or_another_output_exits_2_and_nothing_is_written(tmp_path, capsys, no_work,
                                                                                          argv, needle):
    names = _case1(tmp_path)
    before = {p: digest(p) for p in tmp_path.rglob("*") if p.is_file()}
    listed = sorted(map(str, tmp_path.rglob("*")))
    code, err = run([a.format(**names) for a in argv], capsys)
    assert code == 2 and one_line(err, f"metampc {argv[0]}: error: ") and needle.format(**names) in err, err
    assert {p: digest(p) for p in tmp_path.rglob("*") if p.is_file()} == before
    assert sorted(map(str, tmp_path.rglob("*"))) == listed


def test_01_evaluate_json_on_its_own_config_leaves_the_directory_resumable(tmp_path, capsys, monkeypatch):
    """The issue's case: ``evaluate --json DIR/config.json`` overwrote the configuration with the
    summary, so that DIR could not be resumed.  Refused now; DIR as it was."""
    from metampc_drake.experiments import evaluate as ev
    config = ev.make_config(["ground-truth"], tire=(3.98, 1.27, 0.25), time_limit=0.1)
    ev.prepare_directory(tmp_path / "ev", config)
    saved = digest(tmp_path / "ev" / "config.json")
    code, err = run(["evaluate", "--out", tmp_path / "ev", "--json", tmp_path / "ev" / "config.json"], capsys)
    assert code == 2 and "are the same file" in err
    assert digest(tmp_path / "ev" / "config.json") == saved


# ----------------------------------------------------------------------------- 2: nothing half-written

def _random_png(path, kib=90):
    """A PNG of about ``kib`` KiB (noise does not compress)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    side = int(math.sqrt(kib * 1024 / 3)) + 1
    plt.imsave(path, np.random.default_rng(0).uniform(size=(side, side, 3)))
    return path


def _limit_file_size(kib):
    def limit():
        sigint_default()
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))
    return limit


@pytest.mark.slow
def test_02_a_plot_cut_by_the_file_size_limit_leaves_the_old_file_intact(tmp_path):
    """``ulimit -f 10`` (RLIMIT_FSIZE) in a real process: the 90 KB PNG that ``--plot`` would
    replace is byte-identical afterwards, no temporary file is left, exit 5 with one line; the
    small ``--json`` written before it is complete."""
    png = _random_png(tmp_path / "p.png")
    assert png.stat().st_size > 40 * 1024
    before = digest(png)
    r = real_process(["elbo-landscape", "--num", "101", "--json", tmp_path / "j.json", "--plot", png], tmp_path,
                     preexec_fn=_limit_file_size(10))
    assert r.returncode == 5, r.stderr
    assert one_line(r.stderr, "metampc elbo-landscape: error: cannot write --plot ") and "File too large" in r.stderr
    assert digest(png) == before
    assert listing(tmp_path) == ["j.json", "p.png"]  # no temporary left
    assert len(json.loads((tmp_path / "j.json").read_text())["neg_elbo"]) == 101


_FAKE_MESHCAT_RACE = r"""
import sys
import pydrake.geometry
from metampc_drake.experiments import race as exp

class FakeMeshcat:  # records nothing, serves nothing: its replay is 200 KB of HTML
    def __init__(self, params=None): pass
    def web_url(self): return "http://localhost:7000"
    def StartRecording(self, fps, publish): pass
    def StopRecording(self): pass
    def PublishRecording(self): pass
    def StaticHtml(self): return "<html>" + "x" * 200_000 + "</html>"

pydrake.geometry.Meshcat = FakeMeshcat
exp.race = lambda controller, config, **kw: ({"controller": controller, "completed": True, "laps_completed": 2,
                                              "verdict": {"within_band": True}}, {})
import metampc_drake.cli.race as cli_race
cli_race.print_race = lambda *a: print("summary")
from metampc_drake.cli import main
sys.exit(main(["race", "--controller", "nominal", "--meshcat-html", sys.argv[1]]))
"""


@pytest.mark.slow
def test_02_meshcat_html_cut_by_the_file_size_limit_leaves_the_old_file_intact(tmp_path):
    """The same for ``--meshcat-html`` (the race and Meshcat replaced by fakes in the real process:
    what is tested is the writing), and ``/proc/x.html`` is refused before any work (exit 2)."""
    html = tmp_path / "h.html"
    html.write_text("<html>my earlier replay, 20 KB" + "y" * 20000 + "</html>")
    before = digest(html)
    r = subprocess.run([sys.executable, "-c", _FAKE_MESHCAT_RACE, str(html)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120, preexec_fn=_limit_file_size(10))
    assert r.returncode == 5, r.stderr
    assert one_line(r.stderr, "metampc race: error: cannot write --meshcat-html ") and "File too large" in r.stderr
    assert digest(html) == before and listing(tmp_path) == ["h.html"]
    r = subprocess.run([sys.executable, "-c", _FAKE_MESHCAT_RACE, str(html)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and len(html.read_text()) == 200_013 and listing(tmp_path) == ["h.html"]


def test_02_an_output_where_no_file_can_be_created_exits_2_before_any_work(capsys, no_work):
    code, err = run(["race", "--meshcat-html", "/proc/x.html"], capsys)
    assert code == 2 and one_line(err, "metampc race: error: --meshcat-html /proc/x.html: cannot create a file in /proc")


def test_02_the_atomic_writer_keeps_the_target_until_the_new_file_is_complete(tmp_path):
    """A write that fails half-way (here: the writer raises after 1 MB) leaves the old file and no
    temporary; a new file gets the umask's permissions, a replaced one keeps its own."""
    from metampc_drake.files import OutputError, write_atomic, write_text_atomic
    target = tmp_path / "r.bin"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)

    def half(f):
        f.write(b"x" * 2 ** 20)
        raise OSError(errno.ENOSPC, "No space left on device")
    with pytest.raises(OutputError, match="cannot write .*r.bin: No space left on device") as info:
        write_atomic(target, half)
    assert info.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"old" and listing(tmp_path) == ["r.bin"]
    with pytest.raises(ZeroDivisionError):  # any failure, not only OSError
        write_atomic(target, lambda f: (f.write(b"y"), 1 / 0))
    assert target.read_bytes() == b"old" and listing(tmp_path) == ["r.bin"]
    write_text_atomic(target, "new")
    assert target.read_text() == "new" and stat.S_IMODE(target.stat().st_mode) == 0o640
    umask = os.umask(0o027)
    try:
        write_text_atomic(tmp_path / "sub" / "fresh.txt", "a")
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "sub" / "fresh.txt").stat().st_mode) == 0o640  # 0666 & ~027


# ----------------------------------------------------------------------------- 3: no fixed temporary name

def test_03_a_users_file_named_like_a_temporary_is_never_touched(tmp_path, capsys):
    """``--json J`` with the user's file ``J.tmp`` beside it (consumed before) and with a directory of
    that name (exit 4 after the work before): both left alone, J written."""
    (tmp_path / "j.json.tmp").write_text("my notes")
    code, err = run(["elbo-landscape", "--num", "5", "--json", tmp_path / "j.json"], capsys)
    assert code == 0, err
    assert (tmp_path / "j.json.tmp").read_text() == "my notes" and listing(tmp_path) == ["j.json", "j.json.tmp"]
    (tmp_path / "j.json.tmp").unlink()
    (tmp_path / "j.json.tmp").mkdir()
    code, err = run(["elbo-landscape", "--num", "5", "--json", tmp_path / "j.json"], capsys)
    assert code == 0 and (tmp_path / "j.json.tmp").is_dir() and len(json.loads((tmp_path / "j.json").read_text())["sigma"]) == 5


# ----------------------------------------------------------------------------- 4: no hang on FIFOs

_FIFO_CASES = r"""
import json, os, sys
from pathlib import Path
from metampc_drake.cli import main
tmp = Path(sys.argv[1])
fifo = tmp / "fifo"
os.mkfifo(fifo)
os.mkfifo(tmp / "fifo.csv")
(tmp / "ev").mkdir()
os.mkfifo(tmp / "ev" / "summary.json")
(tmp / "ev2").mkdir()
os.mkfifo(tmp / "ev2" / "config.json")
cases = [["race", "--track", fifo], ["meta-train", "--out", tmp / "c.pt", "--data", fifo],
         ["elbo-landscape", "--data", fifo], ["race", "--controller", "mmpc", "--checkpoint", fifo],
         ["mountain-car", "--checkpoint", fifo], ["race", "--track", "/dev/zero"],
         ["figures", "--out", tmp / "f", "--evaluate-dir", tmp / "ev", "--only", "rmse_boxplot"],
         ["evaluate", "--out", tmp / "ev2", "--methods", "ground-truth", "--realizations", "1", "--quiet"],
         ["meta-train", "--out", tmp / "c.pt", "--data", tmp / "fifo.csv", "--inputs", "x", "--outputs", "y",
          "--task-column", "task"],
         ["meta-test", "--checkpoint", fifo, "--data", fifo],
         ["meta-test", "--checkpoint", sys.argv[2], "--data", tmp / "fifo.csv", "--inputs", "x", "--outputs", "y",
          "--task-column", "task"]]
print(json.dumps([main([str(a) for a in argv]) for argv in cases]))
"""


@pytest.mark.slow
def test_04_fifos_and_devices_as_inputs_are_refused_at_once(tmp_path):
    """A FIFO as ``--track``, ``--data`` (an .npz or a CSV task dataset), ``--checkpoint``, an
    evaluation's ``summary.json`` or its ``config.json`` (open() would block until a writer comes),
    and ``/dev/zero``: exit 1 each, one line each, in a real process that a hang would time out."""
    r = subprocess.run([sys.executable, "-c", _FIFO_CASES, str(tmp_path), str(MC_CKPT)], capture_output=True,
                       text=True, timeout=180, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1]) == [1] * 11, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 11 and all(line.startswith("metampc: error: ") for line in lines), r.stderr
    assert sum("a FIFO (named pipe), not a regular file" in line for line in lines) == 10, r.stderr
    assert "/dev/zero: it is a character device, not a regular file" in lines[5]
    assert not (tmp_path / "c.pt").exists() and not (tmp_path / "f").exists()


def test_04_open_regular_refuses_special_files_without_blocking(tmp_path):
    from metampc_drake.files import NotARegularFile, open_regular, read_regular
    os.mkfifo(tmp_path / "fifo")
    for path, kind in ((tmp_path / "fifo", "a FIFO"), (tmp_path, "a directory"), ("/dev/null", "a character device")):
        with pytest.raises(NotARegularFile, match=kind):
            open_regular(path)
    (tmp_path / "f").write_bytes(b"abcdef")
    assert read_regular(tmp_path / "f") == b"abcdef" and read_regular(tmp_path / "f", 3) == b"abcd"


# ----------------------------------------------------------------------------- 5: stdout never costs a file

@pytest.mark.slow
def test_05_a_closed_stdout_pipe_ends_quietly_after_the_files_are_written(tmp_path):
    """stdout to a pipe whose reader has gone (``| true``): the requested ``--json`` is written,
    nothing on stderr, exit 141 (128 + SIGPIPE)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("METAMPC_DEBUG", None)
    p = subprocess.Popen([sys.executable, "-m", "metampc_drake", "elbo-landscape", "--num", "5", "--json",
                          str(tmp_path / "j.json")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                         env=env)
    p.stdout.close()  # the reader goes away before anything is printed
    err = p.stderr.read().decode()
    assert p.wait(120) == 141 and err == ""
    assert len(json.loads((tmp_path / "j.json").read_text())["sigma"]) == 5


@pytest.mark.slow
def test_05_stdout_on_a_full_device_is_one_line_and_exit_5_after_the_files(tmp_path):
    with open("/dev/full", "w") as full:
        r = real_process(["elbo-landscape", "--num", "5", "--json", tmp_path / "j.json"], tmp_path,
                         stdout=full, stderr=subprocess.PIPE, capture_output=False)
    assert r.returncode == 5
    assert r.stderr == ("metampc: error: cannot write to stdout: No space left on device (the command's files "
                        "were written)\n")
    assert len(json.loads((tmp_path / "j.json").read_text())["sigma"]) == 5


def test_05_the_summary_is_printed_after_the_files(tmp_path, monkeypatch, capsys):
    """Files first: when the summary is printed, ``--json`` and ``--plot`` exist and are complete."""
    from metampc_drake.cli import mountain_car as cli_mc
    seen = []
    real_print = print

    def spy(*args, **kwargs):
        seen.append(((tmp_path / "j.json").is_file(), (tmp_path / "p.png").is_file()))
        real_print(*args, **kwargs)
    monkeypatch.setattr(cli_mc, "print", spy, raising=False)
    code, _ = run(["elbo-landscape", "--num", "5", "--json", tmp_path / "j.json", "--plot", tmp_path / "p.png"], capsys)
    assert code == 0 and seen and all(s == (True, True) for s in seen)
    assert "wrote" in run.out and run.out.index("-ELBO minima") < run.out.index("wrote")


# ----------------------------------------------------------------------------- 6: Ctrl-C during start-up

STARTUP_DELAYS = (0.3, 0.7, 1.2, 1.8, 2.5, 3.5)


@pytest.mark.slow
@pytest.mark.parametrize("delay", STARTUP_DELAYS)
def test_06_ctrl_c_during_start_up_is_130_and_one_line(tmp_path, delay):
    """SIGINT at several moments of ``metampc race``'s start-up (imports of torch and pydrake, the
    thread set-up, the first cold start): exit 130 and exactly ``metampc: interrupted``."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("METAMPC_DEBUG", None)
    p = subprocess.Popen([sys.executable, "-m", "metampc_drake", "race", "--json", str(tmp_path / "r.json")],
                         cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         preexec_fn=sigint_default)
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and err.decode() == "metampc: interrupted\n", (delay, err.decode()[-2000:])
    assert listing(tmp_path) == []


@pytest.mark.slow
def test_06_an_ascii_locale_is_one_line_and_the_environments_status(tmp_path):
    """``LC_ALL=C PYTHONUTF8=0``: pydrake cannot initialize (it reads its own UTF-8 files as ASCII);
    one line naming it and the remedy, exit 5."""
    r = real_process(["race", "--controller", "ground-truth", "--laps", "1"], tmp_path,
                     env={"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"})
    assert r.returncode == 5, r.stderr
    assert one_line(r.stderr, "metampc race: error: the environment cannot import pydrake")
    assert "set PYTHONUTF8=1 or LC_ALL=C.UTF-8" in r.stderr


def test_06_a_missing_package_is_one_line_and_exit_5_a_missing_module_of_ours_a_bug(monkeypatch, capsys):
    from metampc_drake.experiments import race as race_exp

    def missing(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'pydrake'", name="pydrake")
    monkeypatch.setattr(race_exp, "race", missing)
    code, err = run(["race", "--controller", "nominal"], capsys)
    assert code == 5 and one_line(err, "metampc race: error: the environment cannot import pydrake")

    def ours(*args, **kwargs):
        raise ImportError("cannot import name 'x' from 'metampc_drake.models'", name="metampc_drake.models")
    monkeypatch.setattr(race_exp, "race", ours)
    code, err = run(["race", "--controller", "nominal"], capsys)
    assert code == 4 and "unexpected error ImportError" in err


_INTERRUPTED_WRITE = r"""
import os, signal, sys
from metampc_drake.cli import errors
from metampc_drake.files import write_atomic

def write(f):  # 4 MB, then Ctrl-C arrives half-way through the output
    f.write(b"x" * 2 ** 22)
    os.kill(os.getpid(), signal.SIGINT)
    f.write(b"never")

with errors.ProcessGuard():
    write_atomic(sys.argv[1], write)
print("not reached")
"""


@pytest.mark.slow
def test_06_ctrl_c_in_the_middle_of_an_output_leaves_the_old_file_and_no_temporary(tmp_path):
    """The guard ends the process at once on Ctrl-C (no KeyboardInterrupt raised into a library)
    and first removes the temporary file being written: the old file is untouched."""
    target = tmp_path / "r.json"
    target.write_text("old")
    r = subprocess.run([sys.executable, "-c", _INTERRUPTED_WRITE, str(target)], capture_output=True, text=True,
                       timeout=60, preexec_fn=sigint_default)
    assert r.returncode == 130 and r.stderr == "metampc: interrupted\n" and r.stdout == ""
    assert target.read_text() == "old" and listing(tmp_path) == ["r.json"]


# ----------------------------------------------------------------------------- 7: bad files are 1, not 4

def _mc_dataset(path, change=None):
    with np.load(MC_DATA) as z:
        arrays = {k: z[k] for k in z.files}
    if change:
        change(arrays)
    np.savez(path, **arrays)
    return path


def _set(key, value):
    return lambda a: a.__setitem__(key, value)


def _nan_x(a):
    a["task2_X"] = a["task2_X"].copy()
    a["task2_X"][3, 0] = np.nan


BAD_DATASETS = {
    "num_tasks -3": (_set("num_tasks", np.array(-3)), "'num_tasks' = -3 is outside 1..1000"),
    "num_tasks an array": (_set("num_tasks", np.array([7, 7])), "'num_tasks' must be one integer, got shape (2,)"),
    "NaN in X": (_nan_x, "'task2_X' contains NaN/inf"),
    "X of width 2": (lambda a: a.__setitem__("task1_X", np.hstack([a["task1_X"]] * 2)),
                     "'task1_X' has shape (20, 2), expected (K, 1)"),
    "unequal lengths": (lambda a: a.__setitem__("task1_y", a["task1_y"][:-4]), "task 1's arrays have unequal lengths"),
    "an empty task": (lambda a: [a.__setitem__(f"task0_{k}", a[f"task0_{k}"][:0]) for k in "xuXy"],
                      "task 0 is empty (0 samples)"),
    "a string seed": (_set("task0_meta", np.array(["0.3", "a", "19"])), "'task0_meta' must hold numbers"),
    "a missing task": (lambda a: a.pop("task6_y"), "missing array 'task6_y'"),
}


@pytest.mark.parametrize("name", BAD_DATASETS)
def test_07_every_malformed_mountain_car_dataset_exits_1(tmp_path, capsys, name):
    change, needle = BAD_DATASETS[name]
    path = _mc_dataset(tmp_path / "bad.npz", change)
    for argv in (["elbo-landscape", "--data", path], ["meta-train", "--out", tmp_path / "c.pt", "--data", path]):
        code, err = run(argv, capsys)
        assert code == 1 and one_line(err, f"metampc: error: cannot load dataset {path}: ") and needle in err, err
    assert listing(tmp_path) == ["bad.npz"]


def test_07_the_shipped_datasets_load_unchanged(tmp_path):
    """The checks refuse nothing the collectors write: the shipped files load to their arrays."""
    from metampc_drake.experiments import mountain_car as mc_exp
    from metampc_drake.experiments import tires
    data = mc_exp.load_dataset(MC_DATA)
    with np.load(MC_DATA) as z:
        assert len(data["tasks"]) == int(z["num_tasks"])
        for i, t in enumerate(data["tasks"]):
            assert all(np.array_equal(t[k], z[f"task{i}_{k}"]) for k in ("x", "u", "X", "y"))
    mc_exp.save_dataset(data, tmp_path / "again.npz")
    again = mc_exp.load_dataset(tmp_path / "again.npz")
    assert all(np.array_equal(a["X"], b["X"]) and a["steps"] == b["steps"] for a, b in zip(data["tasks"], again["tasks"]))
    tire = tires.load_tire_data(TIRE_DATA)
    with np.load(TIRE_DATA) as z:
        assert all(np.array_equal(t["F"], z[f"task{i}_F"]) for i, t in enumerate(tire["tasks"]))


def _tire_dataset(path, change):
    with np.load(TIRE_DATA) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("change, needle", [
    (lambda a: a.__setitem__("task3_F", np.full_like(a["task3_F"], np.nan)), "'task3_F' contains NaN/inf"),
    (lambda a: a.__setitem__("task0_s", a["task0_s"][:, :1]), "'task0_s' has shape (200, 1), expected (K, 2)"),
    (lambda a: a.__setitem__("info", np.array("not json")), "'info' is not JSON"),
    (lambda a: a.__setitem__("version", np.array(2)), "unsupported tire dataset version 2"),
])
def test_07_malformed_tire_datasets_exit_1(tmp_path, capsys, change, needle):
    path = _tire_dataset(tmp_path / "bad.npz", change)
    code, err = run(["meta-train", "--system", "race-car", "--out", tmp_path / "c.pt", "--data", path], capsys)
    assert code == 1 and one_line(err, "metampc: error: cannot load dataset") and needle in err, err


def test_07_a_track_with_an_integer_beyond_float_exits_1(tmp_path, capsys, no_work):
    text = json.dumps(circle()).replace(json.dumps(circle()["X"][3]), "1" + "0" * 400, 1)
    (tmp_path / "t.json").write_text(text)
    code, err = run(["race", "--track", tmp_path / "t.json"], capsys)
    assert code == 1 and one_line(err) and "track array 'X' holds an integer too large for a float at index 3" in err


def test_07_a_checkpoint_with_a_vanishing_lengthscale_exits_1(tmp_path, capsys, no_work):
    """lengthscale 1e-300: its square underflows to 0 and the kernel's −1/(2ℓ²) is a division by zero."""
    from metampc_drake.learning.checkpoint import CheckpointError, validate_checkpoint
    ck = torch.load(MC_CKPT, weights_only=True)
    for ell in (1e-300, 1e-160, 1e160):
        ck["basis"]["lengthscale"] = ell
        with pytest.raises(CheckpointError, match="'basis.lengthscale' .* is out of range"):
            validate_checkpoint(ck)
    ck["basis"]["lengthscale"] = 1e-300
    torch.save(ck, tmp_path / "c.pt")
    code, err = run(["mountain-car", "--checkpoint", tmp_path / "c.pt"], capsys)
    assert code == 1 and one_line(err) and "'basis.lengthscale' 1e-300 is out of range" in err


# ----------------------------------------------------------------------------- 8: the scheduler, up front

@pytest.mark.parametrize("address, needle", [
    ("tcp://127.0.0.1:1", "nothing answers at 127.0.0.1:1"),
    ("garbage", "'garbage' is not a Dask scheduler address"),
    ("http://127.0.0.1:8786", "is not a Dask scheduler address"),
    ("tcp://127.0.0.1", "is not a Dask scheduler address"),
])
def test_08_an_unreachable_or_malformed_scheduler_exits_2_before_the_directory_is_made(tmp_path, capsys, no_work,
                                                                                         address, needle):
    pytest.importorskip("distributed")
    code, err = run(["evaluate", "--out", tmp_path / "ev", "--scheduler", address], capsys)
    assert code == 2 and one_line(err, "metampc evaluate: error: --scheduler ") and needle in err, err
    assert listing(tmp_path) == []


def test_08_a_scheduler_port_that_answers_is_accepted(tmp_path):
    """The check's positive side: a listening socket on localhost passes it (what Dask then says is
    Dask's); so do the other TCP schemes and a bare HOST:PORT."""
    pytest.importorskip("distributed")
    from metampc_drake.experiments import evaluate as ev
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        for address in (f"tcp://127.0.0.1:{port}", f"127.0.0.1:{port}", f"tls://localhost:{port}"):
            ev.check_scheduler(address, timeout=2.0)


# ----------------------------------------------------------------------------- 9: the directory's own files

def test_09_a_summary_json_that_is_a_directory_is_refused_before_any_race(tmp_path, capsys, no_work):
    (tmp_path / "ev" / "summary.json").mkdir(parents=True)
    code, err = run(["evaluate", "--out", tmp_path / "ev", "--methods", "ground-truth"], capsys)
    assert code == 2 and one_line(err) and f"--out {tmp_path / 'ev'}: its summary.json is a directory" in err
    assert listing(tmp_path / "ev") == ["summary.json"]
    (tmp_path / "ev" / "summary.json").rmdir()
    (tmp_path / "ev" / "results").write_text("not a folder")
    code, err = run(["evaluate", "--out", tmp_path / "ev", "--methods", "ground-truth"], capsys)
    assert code == 2 and "its results is a regular file, not a directory" in err


def test_09_the_library_refuses_it_before_the_races_too(tmp_path, monkeypatch):
    from metampc_drake.experiments import evaluate as ev
    config = ev.make_config(["ground-truth"], tire=(3.98, 1.27, 0.25), time_limit=0.1)
    monkeypatch.setattr(ev, "realization", lambda *a: pytest.fail("raced"))
    (tmp_path / "ev" / "summary.json").mkdir(parents=True)
    with pytest.raises(ev.EvaluationError, match="summary.json is a directory, not a regular file"):
        ev.evaluate(config, 1, tmp_path / "ev", progress=False)
    assert listing(tmp_path / "ev") == ["summary.json"]


# ----------------------------------------------------------------------------- 10: the ELBO's arguments

@pytest.mark.parametrize("argv, needle", [
    (["--noise-std", "1e-320"], "--noise-std 9.99989e-321: its square, the noise variance σ_w², is outside"),
    (["--prior-var", "1e-320"], "--prior-var 9.99989e-321: the prior variance λ is outside"),
    (["--noise-std", "1e300"], "--noise-std 1e+300: its square"),
    (["--sigma-min=-1e308", "--sigma-max=1e308"], "the range's width is not a finite number"),
])
def test_10_elbo_arguments_that_make_the_landscape_non_finite_exit_2(tmp_path, capsys, no_work, argv, needle):
    code, err = run(["elbo-landscape", *argv, "--json", tmp_path / "j.json"], capsys)
    assert code == 2 and one_line(err, "metampc elbo-landscape: error: ") and needle in err, err
    assert listing(tmp_path) == []


def test_10_the_accepted_range_gives_a_finite_landscape(tmp_path, capsys):
    """At the edges of the accepted range the −ELBO is finite at every σ (the truth the range
    claims), and the JSON has no NaN token (a strict parser reads it)."""
    for argv in (["--noise-std", "1e-75"], ["--prior-var", "1e-150"], ["--prior-var", "1e150"],
                 ["--noise-std", "1e-3", "--sigma-min=-1e6", "--sigma-max=1e6"]):
        code, err = run(["elbo-landscape", "--num", "11", *argv, "--json", tmp_path / "j.json"], capsys)
        assert code == 0, (argv, err)
        payload = json.loads((tmp_path / "j.json").read_text(), parse_constant=lambda c: pytest.fail(c))
        assert all(math.isfinite(v) for v in payload["neg_elbo"])


def test_10_json_outputs_never_hold_bare_nan_tokens(tmp_path):
    from metampc_drake.cli.io import write_json
    write_json(tmp_path / "j.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}})
    assert json.loads((tmp_path / "j.json").read_text(), parse_constant=lambda c: pytest.fail(c)) == \
        {"a": None, "b": [1.0, None], "c": {"d": None}}


# ----------------------------------------------------------------------------- 11: a track narrower than the band

def test_11_a_track_narrower_than_the_cars_band_exits_2_before_any_work(tmp_path, capsys, no_work):
    """1.5 mm wide: the MPCC keeps the car's centre 30 mm from each edge, no band is left (raced, it
    "completed" with the car up to 3 cm outside).  ``RaceConfig.check_track`` refuses it, as it
    refuses a tightening that leaves no room: an argument the track cannot take (exit 2)."""
    track = write_track(tmp_path / "t.json", half_width=0.00075)
    for argv in (["race", "--track", track], ["race", "--track", track, "--set", "mpcc.band=none"],
                 ["evaluate", "--out", tmp_path / "ev", "--set", f"track={track}"]):
        code, err = run(argv, capsys)
        assert code == 2 and one_line(err) and "the band leaves no room on track t" in err, err
        assert "its narrowest half width is 0.0007 m, the band keeps 0.0300 m from each edge" in err
    assert listing(tmp_path) == ["t.json"]
    code, err = run(["race", "--track", write_track(tmp_path / "w.json", half_width=0.05), "--set", "mpcc.band=none",
                     "--controller", "ground-truth"], capsys)
    assert code == 4 and "Forbidden" in err  # 50 mm leaves a 20 mm band: accepted (the race is forbidden here)


def test_11_the_race_configuration_refuses_it_in_the_library():
    from metampc_drake.experiments.race_config import RaceConfig
    from metampc_drake.models.track import Track
    with pytest.raises(ValueError, match="the band leaves no room"):
        RaceConfig().check_track(Track.from_dict(circle(half_width=0.00075)))
    RaceConfig().check_track(Track.from_dict(circle(half_width=0.05)))  # 20 mm of band: accepted


# ----------------------------------------------------------------------------- 12: numbers only

@pytest.mark.parametrize("value, needle", [
    ("0.15", "holds a string ('0.15') at index 5"), (True, "holds true/false at index 5"),
    (None, "holds null at index 5"),
    ([1.0], "must be one-dimensional (a list of numbers), got a nested list at index 5"), ({"x": 1}, "holds an object at index 5"),
])
def test_12_non_numbers_in_track_arrays_exit_1_with_their_name(tmp_path, capsys, no_work, value, needle):
    t = circle()
    t["X_o"][5] = value
    (tmp_path / "t.json").write_text(json.dumps(t))
    code, err = run(["race", "--track", tmp_path / "t.json"], capsys)
    assert code == 1 and one_line(err) and f"track array 'X_o' {needle}" in err, err


def test_12_a_whole_array_of_number_strings_is_refused(tmp_path, capsys, no_work):
    t = circle()
    t["X"] = [str(v) for v in t["X"]]
    (tmp_path / "t.json").write_text(json.dumps(t))
    code, err = run(["race", "--track", tmp_path / "t.json"], capsys)
    assert code == 1 and "track array 'X' holds a string ('1.5') at index 0" in err


# ----------------------------------------------------------------------------- 13: checkpoints match and are recorded

def _relabelled(path, **changes):
    ck = torch.load(RACE_CKPT["mmpc"], weights_only=True)
    ck.update(changes)
    torch.save(ck, path)
    return path


def test_13_a_checkpoint_of_another_method_or_system_exits_1(tmp_path, capsys, no_work):
    cases = [
        (["race", "--controller", "mmpc", "--checkpoint", RACE_CKPT["alpaca"]], "a checkpoint of method 'alpaca', not 'mmpc'"),
        (["race", "--controller", "alpaca", "--checkpoint", RACE_CKPT["mmpc-gp"]], "method 'mmpc-gp', not 'alpaca'"),
        (["race", "--controller", "mmpc", "--checkpoint", _relabelled(tmp_path / "mc.pt", system="mountain-car")],
         "a checkpoint for the 'mountain-car' system, not the 'race-car' one"),
        (["evaluate", "--out", tmp_path / "ev", "--methods", "mmpc", "--set", f"checkpoints.mmpc={RACE_CKPT['alpaca']}"],
         "method 'alpaca', not 'mmpc'"),
        (["mountain-car", "--checkpoint", RACE_CKPT["mmpc"]], "for the 'race-car' system, not the 'mountain-car' one"),
    ]
    for argv, needle in cases:
        code, err = run(argv, capsys)
        assert code == 1 and one_line(err) and needle in err, (argv, err)
    assert listing(tmp_path) == ["mc.pt"]


def test_13_the_race_json_records_the_checkpoints_path_method_and_sha256(tmp_path, capsys, monkeypatch):
    from metampc_drake.experiments import race as race_exp
    from metampc_drake.cli import race as race_cli
    monkeypatch.setattr(race_exp, "race", lambda controller, config, **kw: (
        {"controller": controller, "completed": True, "laps_completed": config.laps, "verdict": {"within_band": True}},
        {}))
    monkeypatch.setattr(race_cli, "print_race", lambda *a: None)
    mine = tmp_path / "mine.pt"
    mine.write_bytes(RACE_CKPT["mmpc-gp"].read_bytes())
    for argv, path, method in ((["--controller", "mmpc"], RACE_CKPT["mmpc"], "mmpc"),
                               (["--controller", "mmpc-gp", "--checkpoint", mine], mine, "mmpc-gp")):
        assert run(["race", *argv, "--json", tmp_path / "r.json"], capsys)[0] == 0
        recorded = json.loads((tmp_path / "r.json").read_text())["checkpoint"]
        assert recorded == {"path": str(Path(path).resolve()), "method": method, "system": "race-car",
                            "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest()}
    assert run(["race", "--controller", "nominal", "--json", tmp_path / "r.json"], capsys)[0] == 0
    assert json.loads((tmp_path / "r.json").read_text())["checkpoint"] is None


def test_13_an_evaluation_records_the_checkpoints_and_refuses_a_mismatch(tmp_path):
    from metampc_drake.experiments import evaluate as ev
    config = ev.make_config(["mmpc", "alpaca"], tire=(3.98, 1.27, 0.25), time_limit=0.1,
                            checkpoints={"alpaca": str(RACE_CKPT["alpaca"])})
    assert config["checkpoints"]["mmpc"] == {"shipped": SHIPPED["race-car"]["mmpc"],
                                             "sha256": hashlib.sha256(RACE_CKPT["mmpc"].read_bytes()).hexdigest()}
    assert config["checkpoints"]["alpaca"] == {"path": str(RACE_CKPT["alpaca"].resolve()),
                                               "sha256": hashlib.sha256(RACE_CKPT["alpaca"].read_bytes()).hexdigest()}
    with pytest.raises(ev.EvaluationError, match="of method 'alpaca', not a race-car one of 'mmpc'"):
        ev.make_config(["mmpc"], tire=(3.98, 1.27, 0.25), checkpoints={"mmpc": str(RACE_CKPT["alpaca"])})


# ----------------------------------------------------------------------------- 14: argparse in one line

@pytest.mark.parametrize("argv, needle", [
    (["race", "--laps", "x"], "metampc race: error: --laps: laps must be an integer, got 'x'"),
    (["meta-train", "--method", "maml", "--out", "c.pt"], "metampc meta-train: error: argument --method: invalid choice"),
    (["race", "--bogus"], "metampc race: error: unrecognized arguments: --bogus (see metampc race --help)"),
    ([], "metampc: error: the following arguments are required: COMMAND (see metampc --help)"),
    (["drive"], "metampc: error: argument COMMAND: invalid choice: 'drive'"),
    (["evaluate"], "metampc evaluate: error: the following arguments are required: --out"),
])
def test_14_argparse_errors_are_one_line_and_usage_is_for_help(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, err = run(argv, capsys)
    assert code == 2 and one_line(err) and needle in err and "usage:" not in err, err
    assert run.out == "" and listing(tmp_path) == []


def test_14_help_shows_the_usage_on_stdout(capsys):
    code, err = run(["race", "--help"], capsys)
    assert code == 0 and err == "" and run.out.startswith("usage: metampc race")


# ----------------------------------------------------------------------------- 15: a bug is 4, debug or not

@pytest.mark.parametrize("debug", [False, True])
def test_15_a_bug_exits_4_with_or_without_metampc_debug(monkeypatch, capsys, debug):
    from metampc_drake.experiments import race as race_exp

    def broken(*args, **kwargs):
        raise KeyError("an injected bug")
    monkeypatch.setattr(race_exp, "race", broken)
    if debug:
        monkeypatch.setenv("METAMPC_DEBUG", "1")
    code, err = run(["race", "--controller", "nominal"], capsys)
    assert code == 4
    last = err.splitlines()[-1]
    assert last.startswith("metampc race: unexpected error KeyError: 'an injected bug' (a bug")
    assert ("Traceback (most recent call last)" in err) == debug and (err.count("\n") == 1) != debug


# ----------------------------------------------------------------------------- 16: the Python API

def test_16_track_project_far_away_is_a_value_error_near_is_the_brute_force_answer():
    from metampc_drake.models.track import MAX_PROJECTION_DISTANCE_M, Track
    track = Track.paper()
    for X, Y in ((1e300, 1e300), (np.array([0.0, 1e300]), np.array([0.0, 0.0])), (2e6, 0.0)):
        with pytest.raises(ValueError, match=f"farther than {MAX_PROJECTION_DISTANCE_M:g} m from the track".replace("+", "\\+")):
            track.project(X, Y)
    with pytest.raises(ValueError, match="not finite"):
        track.project(float("nan"), 0.0)
    with pytest.raises(TypeError, match="X must be real numbers, got complex128"):
        track.project(1 + 1j, 0.0)
    with pytest.raises(TypeError, match="must be real numbers"):
        track.project(np.array(["1.0"]), np.array([0.0]))
    assert np.isnan(track.project(float("nan"), 0.0, s_guess=1.0)[1])  # a diverged rollout: NaN, as before
    # far but within the bound: the distance is the brute-force distance to the centre line
    s = np.linspace(0.0, track.length, 200_000, endpoint=False)
    for X, Y in ((1e5, -3e5), (-4e3, 2.5)):
        _, e_c, _ = track.project(X, Y)
        nearest = np.min(np.hypot(*(track.position(s) - [X, Y]).T))
        assert abs(e_c) == pytest.approx(nearest, rel=1e-9)


def test_16_mpcc_solve_refuses_a_far_away_or_malformed_state():
    from metampc_drake.control.mpcc import ground_truth_mpcc
    from metampc_drake.models.tires import base_tire_pair
    from metampc_drake.models.track import Track
    mpcc, alpha = ground_truth_mpcc(Track.paper(), base_tire_pair(), solver="rti")
    with pytest.raises(ValueError, match="x0's position .* is farther than"):
        mpcc.solve(np.array([1e300, 1e300, 0.0, 1.0, 0.0, 0.0]), alpha)
    with pytest.raises(ValueError, match="x0 must hold 6 numbers, got shape \\(5,\\)"):
        mpcc.solve(np.zeros(5), alpha)
    with pytest.raises(TypeError, match="x0 must be real numbers"):
        mpcc.solve(np.zeros(6, complex), alpha)
    sol, _ = mpcc.solve(np.array([np.nan, 0.0, 0.0, 1.0, 0.0, 0.0]), alpha)  # non-finite: a failed solve, as before
    assert not sol.success


def test_16_constructors_refuse_what_they_cannot_use():
    from metampc_drake.builders import build_mountain_car_diagram, build_race_diagram, make_simulator, perfect_model
    from metampc_drake.control.mpcc import ground_truth_mpcc
    from metampc_drake.models.tires import base_tire_pair
    from metampc_drake.models.track import Track, TrackError
    tires = base_tire_pair()
    with pytest.raises(TypeError, match="ground_truth_mpcc: track must be a Track, got NoneType"):
        ground_truth_mpcc(None, tires)
    with pytest.raises(TypeError, match="ground_truth_mpcc: tires must be a TirePair, got tuple"):
        ground_truth_mpcc(Track.paper(), (1, 2))
    mpcc, alpha = ground_truth_mpcc(Track.paper(), tires, solver="rti")
    with pytest.raises(TypeError, match="build_race_diagram: track must be a Track, got NoneType"):
        build_race_diagram(None, tires, mpcc, alpha)
    with pytest.raises(ValueError, match="alpha must hold the MPCC's 2 finite tire weights, got 3"):
        build_race_diagram(Track.paper(), tires, mpcc, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="forgetting must be in \\(0, 1\\]"):
        build_race_diagram(Track.paper(), tires, mpcc, alpha, forgetting=0.0)
    paper = json.loads(data_path("paper_track.json").read_text())
    with pytest.raises(TrackError, match="track array 'X' is complex"):
        Track(**{k: np.asarray(v) + 1j for k, v in paper.items()})
    diagram = build_mountain_car_diagram(0.4, perfect_model(0.4), learn=False).diagram
    for seed, kind in ((2 ** 40, ValueError), (-1, ValueError), (2 ** 32, ValueError), (1.5, TypeError),
                       (True, TypeError)):
        with pytest.raises(kind, match="make_simulator: seed"):
            make_simulator(diagram, seed)
    with pytest.raises(TypeError, match="make_simulator: diagram must be a pydrake Diagram"):
        make_simulator(None, 0)
    make_simulator(diagram, 2 ** 32 - 1)  # the largest seed is a seed


def test_16_figures_with_a_summary_that_is_a_directory_names_it(tmp_path, capsys, no_work):
    (tmp_path / "ev" / "summary.json").mkdir(parents=True)
    code, err = run(["figures", "--out", tmp_path / "f", "--evaluate-dir", tmp_path / "ev"], capsys)
    assert code == 1 and one_line(err) and "its summary.json is a directory, not a regular file" in err
    assert not (tmp_path / "f").exists()

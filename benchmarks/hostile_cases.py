"""Issue 34's sixteen hostile-input cases, each run as a real ``metampc`` process (or a Python
snippet for the API cases) against a source tree: exit status, stderr (line count and first
line) and what happened to the files.  Not a test: it records what a tree does, so that two trees
can be compared (``--table BEFORE.json AFTER.json`` prints the before → after table).

    python benchmarks/hostile_cases.py --root /path/to/tree --json cases.json
    python benchmarks/hostile_cases.py --table before.json after.json > table.md

Every input is built in a fresh temporary directory; the source tree is put first on PYTHONPATH.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TIMEOUT = 60  #: s; a case still running then is reported as hanging
RACE = ["race", "--controller", "ground-truth", "--laps", "1"]


def circle(half_width=0.15, radius=1.5, n=200):
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    r_in, r_out = radius - half_width, radius + half_width
    return {"X": (radius * c).tolist(), "Y": (radius * s).tolist(), "X_i": (r_in * c).tolist(),
            "Y_i": (r_in * s).tolist(), "X_o": (r_out * c).tolist(), "Y_o": (r_out * s).tolist()}


class Runner:
    def __init__(self, root: Path):
        self.root = root
        self.env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
                        MKL_NUM_THREADS="1")
        self.env.pop("METAMPC_DEBUG", None)

    def popen(self, argv, cwd, env=None, **kw):
        return subprocess.Popen([sys.executable, "-m", "metampc_drake", *map(str, argv)], cwd=cwd,
                                env={**self.env, **(env or {})}, stderr=subprocess.PIPE, text=True, **kw)

    def run(self, argv, cwd, env=None, stdout=subprocess.DEVNULL, preexec_fn=None, python=None):
        t0 = time.perf_counter()
        cmd = [sys.executable, "-c", python] if python else [sys.executable, "-m", "metampc_drake", *map(str, argv)]
        if python:
            stdout = subprocess.PIPE
        out = ""
        try:
            r = subprocess.run(cmd, cwd=cwd, env={**self.env, **(env or {})}, stdout=stdout, stderr=subprocess.PIPE,
                               text=True, timeout=TIMEOUT, preexec_fn=preexec_fn)
            code, err, out = r.returncode, r.stderr, r.stdout or ""
        except subprocess.TimeoutExpired as e:
            err = e.stderr.decode() if isinstance(e.stderr, bytes) else (e.stderr or "")
            code = f"hangs (> {TIMEOUT} s)"
        result = {"status": code, "stderr_lines": len(err.splitlines()), "first": first_line(err),
                  "seconds": round(time.perf_counter() - t0, 1)}
        if out.strip():
            result["note"] = "printed: " + out.strip().splitlines()[-1][:100]
        return result


def first_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if not lines:
        return ""
    # a traceback: its last line says what
    line = lines[-1] if lines[0].startswith("Traceback") or len(lines) > 3 else lines[0]
    return line[:220]


def digest(path: Path):
    return hashlib.sha256(path.read_bytes()).hexdigest()[:12] if path.is_file() else None


def leftovers(d: Path, keep):
    return sorted(p.name for p in d.iterdir() if p.name not in keep)


def sigint_default():
    """The child takes Ctrl-C as a terminal's foreground job does (a background shell job, as this
    driver may be, starts its children with SIGINT ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def fsize_limit(kib):
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))
    return limit


# ----------------------------------------------------------------------------- the cases

def run_all(R: Runner, only=None):
    out = {}

    def case(key, what):
        def deco(fn):
            if only and not any(key.startswith(o) for o in only):
                return fn
            with tempfile.TemporaryDirectory() as d:
                d = Path(d)
                try:
                    res = fn(d)
                except Exception as e:  # the driver's own failure: recorded, not fatal
                    res = {"status": "driver error", "first": f"{type(e).__name__}: {e}", "stderr_lines": 0}
            res["what"] = what
            out[key] = res
            print(f"{key}: {res.get('status')} {res.get('first', '')[:120]} {res.get('note', '')}", file=sys.stderr,
                  flush=True)
            return fn
        return deco

    data = R.root / "metampc_drake" / "data"

    # 1 ------------------------------------------------------------------------------------------
    @case("1a", "race --track T --json T")
    def _(d):
        t = d / "t.json"
        t.write_text(json.dumps(circle()))
        before = digest(t)
        r = R.run([*RACE, "--track", t, "--json", t], d)
        r["note"] = "T kept" if digest(t) == before else "T overwritten"
        return r

    @case("1b", "race --controller mmpc --checkpoint C --meshcat-html C")
    def _(d):
        c = d / "c.pt"
        c.write_bytes((data / "race_car_mmpc.pt").read_bytes())
        before = digest(c)
        r = R.run(["race", "--controller", "mmpc", "--laps", "1", "--checkpoint", c, "--meshcat-html", c], d)
        r["note"] = "C kept" if digest(c) == before else "C overwritten"
        return r

    @case("1c", "race --json X --plot X")
    def _(d):
        r = R.run([*RACE, "--json", d / "x.png", "--plot", d / "x.png"], d)
        r["note"] = f"files {leftovers(d, ())}"
        return r

    @case("1d", "evaluate --out DIR --json DIR/config.json")
    def _(d):
        ev = d / "ev"
        argv = ["evaluate", "--out", ev, "--methods", "ground-truth,nominal", "--realizations", "1",
                "--set", "time_limit=1", "--quiet"]
        r = R.run([*argv, "--json", ev / "config.json"], d)
        again = R.run(argv, d)
        r["note"] = f"resume afterwards: exit {again['status']}"
        return r

    @case("1e", "race --json H where H is a hard link of the track T")
    def _(d):
        t = d / "t.json"
        t.write_text(json.dumps(circle()))
        os.link(t, d / "h.json")
        before = digest(t)
        r = R.run([*RACE, "--track", t, "--json", d / "h.json"], d)
        r["note"] = "T kept" if digest(t) == before else "T overwritten"
        return r

    # 2 ------------------------------------------------------------------------------------------
    def png(d):
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(8, 6))
        ax.imshow(np.random.default_rng(0).uniform(size=(120, 160)))
        p = d / "p.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        return p

    @case("2a", "race --plot P (an existing 90 KB PNG) under ulimit -f 10")
    def _(d):
        p = png(d)
        before, size = digest(p), p.stat().st_size
        r = R.run([*RACE, "--plot", p], d, preexec_fn=fsize_limit(10))
        r["note"] = (f"P ({size // 1024} KB) " + ("kept" if digest(p) == before else f"now {p.stat().st_size} B")
                     + f"; other files {leftovers(d, ('p.png',))}")
        return r

    @case("2b", "race --meshcat-html H (existing) under ulimit -f 10")
    def _(d):
        h = d / "h.html"
        h.write_text("<html>" + "x" * 20000 + "</html>")
        before = digest(h)
        r = R.run([*RACE, "--meshcat-html", h], d, preexec_fn=fsize_limit(10))
        r["note"] = ("H kept" if digest(h) == before else f"H now {h.stat().st_size} B") + \
            f"; other files {leftovers(d, ('h.html',))}"
        return r

    @case("2c", "race --meshcat-html /proc/x.html")
    def _(d):
        return R.run([*RACE, "--meshcat-html", "/proc/x.html"], d)

    # 3 ------------------------------------------------------------------------------------------
    @case("3a", "elbo-landscape --json J with the user's file J.tmp beside it")
    def _(d):
        (d / "j.json.tmp").write_text("my notes")
        r = R.run(["elbo-landscape", "--num", "5", "--json", d / "j.json"], d)
        r["note"] = "J.tmp kept" if (d / "j.json.tmp").is_file() and (d / "j.json.tmp").read_text() == "my notes" \
            else "J.tmp consumed"
        return r

    @case("3b", "race --json J with a directory J.tmp beside it")
    def _(d):
        (d / "j.json.tmp").mkdir()
        r = R.run([*RACE, "--json", d / "j.json"], d)
        r["note"] = f"J written: {(d / 'j.json').is_file()}"
        return r

    # 4 ------------------------------------------------------------------------------------------
    @case("4a", "race --track FIFO")
    def _(d):
        os.mkfifo(d / "f")
        return R.run([*RACE, "--track", d / "f"], d)

    @case("4b", "meta-train --data FIFO")
    def _(d):
        os.mkfifo(d / "f")
        return R.run(["meta-train", "--out", d / "c.pt", "--data", d / "f"], d)

    @case("4c", "race --checkpoint FIFO")
    def _(d):
        os.mkfifo(d / "f")
        return R.run(["race", "--controller", "mmpc", "--checkpoint", d / "f"], d)

    # 5 ------------------------------------------------------------------------------------------
    def piped(d, reader):
        j = d / "j.json"
        p = R.popen([*RACE, "--json", j], d, stdout=subprocess.PIPE)
        t0 = time.perf_counter()
        reader(p.stdout)
        p.stdout.close()
        try:
            err = p.stderr.read()
            code = p.wait(TIMEOUT)
        except subprocess.TimeoutExpired:
            p.kill()
            code, err = "hang", ""
        return {"status": code, "stderr_lines": len(err.splitlines()), "first": first_line(err),
                "seconds": round(time.perf_counter() - t0, 1), "note": f"--json written: {j.is_file()}"}

    @case("5a", "race --json J | head -c1")
    def _(d):
        return piped(d, lambda f: f.read(1))

    @case("5b", "race --json J | true")
    def _(d):
        return piped(d, lambda f: None)

    @case("5c", "race --json J > /dev/full")
    def _(d):
        with open("/dev/full", "w") as full:
            r = R.run([*RACE, "--json", d / "j.json"], d, stdout=full)
        r["note"] = f"--json written: {(d / 'j.json').is_file()}"
        return r

    # 6 ------------------------------------------------------------------------------------------
    for delay in (0.5, 1.0, 2.0, 2.5, 3.0, 3.5):
        @case(f"6a-{delay}", f"Ctrl-C (SIGINT) {delay} s into `metampc race`")
        def _(d, delay=delay):
            p = R.popen(["race"], d, stdout=subprocess.DEVNULL, preexec_fn=sigint_default)
            time.sleep(delay)
            p.send_signal(signal.SIGINT)
            err = p.stderr.read()
            code = p.wait(TIMEOUT)
            return {"status": code, "stderr_lines": len(err.splitlines()), "first": first_line(err)}

    @case("6b", "LC_ALL=C PYTHONUTF8=0 metampc race")
    def _(d):
        return R.run(RACE, d, env={"LC_ALL": "C", "LANG": "C", "PYTHONUTF8": "0", "PYTHONCOERCECLOCALE": "0"})

    # 7 ------------------------------------------------------------------------------------------
    @case("7a", "race --track T with the integer 10**400 in X")
    def _(d):
        text = json.dumps(circle()).replace(json.dumps(circle()["X"][3]), "1" + "0" * 400, 1)
        (d / "t.json").write_text(text)
        return R.run([*RACE, "--track", d / "t.json"], d)

    @case("7b", "mountain-car --checkpoint C with lengthscale 1e-300")
    def _(d):
        import torch
        c = torch.load(data / "mountain_car_mmpc.pt", weights_only=True)
        c["basis"]["lengthscale"] = 1e-300
        torch.save(c, d / "c.pt")
        return R.run(["mountain-car", "--realizations", "1", "--checkpoint", d / "c.pt"], d)

    def dataset(d, change):
        with np.load(data / "mountain_car_tasks.npz") as z:
            arrays = {k: z[k] for k in z.files}
        change(arrays)
        np.savez(d / "bad.npz", **arrays)
        return d / "bad.npz"

    def set_(key, value):
        return lambda a: a.__setitem__(key, value)

    def nan_x(a):
        a["task2_X"] = a["task2_X"].copy()
        a["task2_X"][3, 0] = np.nan

    bad_sets = {
        "7c": ("num_tasks -3", set_("num_tasks", np.array(-3))),
        "7d": ("num_tasks an array", set_("num_tasks", np.array([7, 7]))),
        "7e": ("NaN in X", nan_x),
        "7f": ("X of width 2", lambda a: a.__setitem__("task1_X", np.hstack([a["task1_X"], a["task1_X"]]))),
        "7g": ("X and y of unequal lengths", lambda a: a.__setitem__("task1_y", a["task1_y"][:-4])),
        "7h": ("an empty task", lambda a: [a.__setitem__(f"task0_{k}", a[f"task0_{k}"][:0]) for k in "uXy"]),
    }
    for key, (what, change) in bad_sets.items():
        @case(key, f"elbo-landscape --data D: a dataset with {what}")
        def _(d, change=change):
            return R.run(["elbo-landscape", "--num", "5", "--data", dataset(d, change)], d)

    @case("7i", "meta-train --data D: a dataset with NaN in X")
    def _(d):
        return R.run(["meta-train", "--out", d / "c.pt", "--data", dataset(d, nan_x), "--quiet"], d)

    # 8 ------------------------------------------------------------------------------------------
    for key, address in (("8a", "tcp://127.0.0.1:1"), ("8b", "garbage"), ("8c", "http://127.0.0.1:8786")):
        @case(key, f"evaluate --scheduler {address}")
        def _(d, address=address):
            r = R.run(["evaluate", "--out", d / "ev", "--scheduler", address, "--realizations", "1", "--methods",
                       "ground-truth", "--set", "time_limit=1", "--quiet"], d)
            r["note"] = f"DIR created: {(d / 'ev').exists()}"
            return r

    # 9 ------------------------------------------------------------------------------------------
    @case("9", "evaluate --out DIR with DIR/summary.json a directory")
    def _(d):
        (d / "ev" / "summary.json").mkdir(parents=True)
        r = R.run(["evaluate", "--out", d / "ev", "--realizations", "1", "--methods", "ground-truth,nominal",
                   "--set", "time_limit=1", "--quiet"], d)
        r["note"] = f"left in DIR: {leftovers(d / 'ev', ('summary.json',))}"
        return r

    # 10 -----------------------------------------------------------------------------------------
    for key, extra in (("10a", ["--noise-std", "1e-320"]), ("10b", ["--prior-var", "1e-320"]),
                       ("10c", ["--noise-std", "1e300"]), ("10d", ["--sigma-min=-1e308", "--sigma-max=1e308"])):
        @case(key, "elbo-landscape " + " ".join(extra) + " --json J")
        def _(d, extra=extra):
            r = R.run(["elbo-landscape", *extra, "--json", d / "j.json"], d)
            j = d / "j.json"
            r["note"] = ("J: " + ("has NaN" if "NaN" in j.read_text() else "finite")) if j.is_file() else "no J"
            return r

    # 11 -----------------------------------------------------------------------------------------
    @case("11", "race --track T: a track 1.5 mm wide")
    def _(d):
        (d / "t.json").write_text(json.dumps(circle(half_width=0.00075)))
        r = R.run([*RACE, "--track", d / "t.json", "--json", d / "r.json"], d)
        if (d / "r.json").is_file():
            res = json.loads((d / "r.json").read_text())
            r["note"] = f"completed {res['completed']}, max violation {res['max_boundary_violation_m']:.3f} m"
        return r

    # 12 -----------------------------------------------------------------------------------------
    def typed(d, value):
        t = circle()
        t["X_o"][5] = value
        (d / "t.json").write_text(json.dumps(t))
        return d / "t.json"

    @case("12a", 'race --track T: "0.15"-style strings in the arrays')
    def _(d):
        t = circle()
        t["X"] = [str(v) for v in t["X"]]
        (d / "t.json").write_text(json.dumps(t))
        return R.run([*RACE, "--track", d / "t.json"], d)

    @case("12b", "race --track T: true in an array")
    def _(d):
        return R.run([*RACE, "--track", typed(d, True)], d)

    @case("12c", "race --track T: null in an array")
    def _(d):
        return R.run([*RACE, "--track", typed(d, None)], d)

    # 13 -----------------------------------------------------------------------------------------
    @case("13a", "race --controller mmpc --checkpoint race_car_alpaca.pt")
    def _(d):
        r = R.run(["race", "--controller", "mmpc", "--laps", "1", "--checkpoint", data / "race_car_alpaca.pt",
                   "--json", d / "r.json"], d)
        if (d / "r.json").is_file():
            r["note"] = f"JSON records the checkpoint: {'checkpoint' in json.loads((d / 'r.json').read_text())}"
        return r

    @case("13b", "race --controller mmpc --checkpoint C relabelled system: mountain-car")
    def _(d):
        import torch
        c = torch.load(data / "race_car_mmpc.pt", weights_only=True)
        c["system"] = "mountain-car"
        torch.save(c, d / "c.pt")
        return R.run(["race", "--controller", "mmpc", "--laps", "1", "--checkpoint", d / "c.pt"], d)

    @case("13c", "race --controller mmpc --json J: what J records of the checkpoint")
    def _(d):
        r = R.run(["race", "--controller", "mmpc", "--laps", "1", "--json", d / "r.json"], d)
        if (d / "r.json").is_file():
            ck = json.loads((d / "r.json").read_text()).get("checkpoint")
            r["note"] = "checkpoint: " + ("not recorded" if ck is None else ", ".join(sorted(ck)))
        return r

    # 14 -----------------------------------------------------------------------------------------
    @case("14", "race --laps x (an argparse error)")
    def _(d):
        return R.run(["race", "--laps", "x"], d)

    # 15 -----------------------------------------------------------------------------------------
    @case("15", "METAMPC_DEBUG=1 on an exit-4 case (a bug injected into the race)")
    def _(d):
        snippet = ("import sys\nfrom metampc_drake.experiments import race\n"
                   "def boom(*a, **k):\n    raise RuntimeError('an injected bug')\n"
                   "race.race = boom\nfrom metampc_drake.cli import main\n"
                   "sys.exit(main(['race', '--controller', 'nominal']))\n")
        r = R.run(None, d, env={"METAMPC_DEBUG": "1"}, python=snippet)
        plain = R.run(None, d, python=snippet)
        r["note"] = f"without METAMPC_DEBUG: exit {plain['status']}"
        return r

    # 16 -----------------------------------------------------------------------------------------
    api = {
        "16a": ("Track.paper().project(1e300, 1e300)",
                "from metampc_drake.models.track import Track\nTrack.paper().project(1e300, 1e300)"),
        "16b": ("Mpcc.solve(x0 = 1e300 position)",
                "import numpy as np\nfrom metampc_drake.models.track import Track\n"
                "from metampc_drake.models.tires import base_tire_pair\n"
                "from metampc_drake.control.mpcc import ground_truth_mpcc\n"
                "m, a = ground_truth_mpcc(Track.paper(), base_tire_pair())\n"
                "m.solve(np.array([1e300, 1e300, 0, 1, 0, 0.0]), a)"),
        "16c": ("ground_truth_mpcc(None, tires)",
                "from metampc_drake.models.tires import base_tire_pair\n"
                "from metampc_drake.control.mpcc import ground_truth_mpcc\n"
                "m, a = ground_truth_mpcc(None, base_tire_pair())\nprint('accepted')"),
        "16d": ("build_race_diagram(track=None, ...)",
                "from metampc_drake.models.track import Track\nfrom metampc_drake.models.tires import base_tire_pair\n"
                "from metampc_drake.control.mpcc import ground_truth_mpcc\n"
                "from metampc_drake.builders import build_race_diagram\n"
                "m, a = ground_truth_mpcc(Track.paper(), base_tire_pair())\n"
                "build_race_diagram(None, base_tire_pair(), m, a)\nprint('accepted')"),
        "16e": ("Track(complex arrays)",
                "import json, numpy as np\nfrom metampc_drake.models.track import Track\n"
                "from metampc_drake.data import data_path\n"
                "t = json.loads(data_path('paper_track.json').read_text())\n"
                "t = {k: np.asarray(v) + 1j for k, v in t.items()}\n"
                "print('accepted, length', Track(**t).length)"),
        "16f": ("make_simulator(diagram, seed=2**40)",
                "from metampc_drake.builders import build_mountain_car_diagram, make_simulator, perfect_model\n"
                "b = build_mountain_car_diagram(0.4, perfect_model(0.4), learn=False)\n"
                "make_simulator(b.diagram, 2**40)\nprint('accepted')"),
    }
    for key, (what, snippet) in api.items():
        @case(key, what)
        def _(d, snippet=snippet):
            wrapped = ("import sys\ntry:\n" + "".join(f"    {ln}\n" for ln in snippet.splitlines())
                       + "except Exception as e:\n    print(f'{type(e).__name__}: {e}', file=sys.stderr)\n"
                       "    sys.exit(1)\n")
            return R.run(None, d, python="import numpy as np\n" + wrapped)

    @case("16g", "figures --evaluate-dir DIR with DIR/summary.json a directory")
    def _(d):
        (d / "ev" / "summary.json").mkdir(parents=True)
        return R.run(["figures", "--out", d / "f", "--evaluate-dir", d / "ev", "--only", "rmse_boxplot"], d)

    return out


# ----------------------------------------------------------------------------- the table

def shown(text: str) -> str:
    """A message as the table shows it: each case's temporary directory as $TMP, a tree as <tree>."""
    text = re.sub(r"/tmp/tmp[A-Za-z0-9_]+", "$TMP", text)
    return re.sub(r"/work/wt/[A-Za-z0-9_-]+", "<tree>", text)


def cell(r):
    if r is None:
        return "–"
    text = f"**{r['status']}**"
    if r.get("first"):
        text += f", {r['stderr_lines']} line{'s' if r['stderr_lines'] != 1 else ''}: `{shown(r['first'])[:170]}`"
    elif r.get("stderr_lines") == 0:
        text += ", silent"
    if r.get("note"):
        text += f" ({r['note']})"
    return text.replace("|", "\\|")


def table(before: dict, after: dict) -> str:
    keys = sorted(set(before) | set(after), key=lambda k: (int("".join(c for c in k.split("-")[0] if c.isdigit())),
                                                           k))
    lines = ["| case | what | before | after |", "|---|---|---|---|"]
    for k in keys:
        what = (after.get(k) or before.get(k))["what"]
        lines.append(f"| {k} | {what.replace('|', chr(92) + '|')} | {cell(before.get(k))} | {cell(after.get(k))} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, help="the source tree to run (its metampc_drake package)")
    p.add_argument("--json", type=Path, help="write the cases' outcomes here")
    p.add_argument("--only", help="comma-separated case prefixes (e.g. 1,6a)")
    p.add_argument("--table", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = p.parse_args(argv)
    if args.table:
        print(table(*(json.loads(path.read_text()) for path in args.table)), end="")
        return 0
    out = run_all(Runner(args.root.resolve()), only=args.only.split(",") if args.only else None)
    if args.json:
        previous = json.loads(args.json.read_text()) if args.json.is_file() and args.only else {}
        args.json.write_text(json.dumps({**previous, **out}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

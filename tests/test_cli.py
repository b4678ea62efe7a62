"""The ``metampc`` command line: help, argument errors (exit 2), bad checkpoints (exit 1, one line, no
traceback, no output), and the figures of elbo-landscape / meta-train against independent truths.

Exit codes and "no traceback" are checked on a real interpreter (``python -m metampc_drake``); the
figure-producing commands run in-process through ``cli.main`` where that is faster.
"""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from metampc_drake.cli import data_path, main
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint

SHIPPED_CKPT = data_path("mountain_car_mmpc.pt")
SHIPPED_DATA = data_path("mountain_car_tasks.npz")
SUBCOMMANDS = ("collect", "meta-train", "meta-test", "elbo-landscape", "mountain-car")


def run_cli(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "metampc_drake", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


# ----------------------------------------------------------------------------- help and arguments

@pytest.mark.slow
@pytest.mark.parametrize("command", [None, *SUBCOMMANDS])
def test_help(command):
    args = ["--help"] if command is None else [command, "--help"]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("usage: metampc" + ("" if command is None else f" {command}"))
    assert r.stderr == ""
    if command is None:
        for sub in SUBCOMMANDS:
            assert sub in r.stdout


@pytest.mark.slow
@pytest.mark.parametrize("args, message", [
    (["meta-train", "--method", "maml", "--out", "x.pt"], "argument --method: invalid choice: 'maml'"),
    (["meta-train", "--features", "0", "--out", "x.pt"], "argument --features: must be in 1..256, got 0"),
    (["meta-train", "--features", "-3", "--out", "x.pt"], "argument --features: must be in 1..256, got -3"),
    (["mountain-car", "--theta1", "nan"], "argument --theta1: expected a finite number, got 'nan'"),
    (["elbo-landscape", "--num", "0"], "argument --num: must be in 2..100000, got 0"),
])
def test_bad_arguments_exit_2(tmp_path, args, message):
    r = run_cli(*args, "--json", "out.json", cwd=tmp_path)
    assert r.returncode == 2
    assert message in r.stderr
    assert r.stderr.startswith(f"metampc {args[0]}: error: ") and r.stderr.count("\n") == 1  # one line, no usage
    assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written (no checkpoint, no JSON)


def test_bad_arguments_in_process(capsys):
    assert main(["meta-train", "--features", "-3", "--out", "x.pt"]) == 2
    err = capsys.readouterr().err
    assert err == ("metampc meta-train: error: argument --features: must be in 1..256, got -3 "
                   "(see metampc meta-train --help)\n")


# ----------------------------------------------------------------------------- bad checkpoints

class CodeCarrier:
    """Unpickling this object runs code: it creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').close()",)


def shipped():
    return torch.load(SHIPPED_CKPT, map_location="cpu", weights_only=True)


def make_bad(kind, path, marker):
    if kind == "truncated":
        blob = Path(SHIPPED_CKPT).read_bytes()
        path.write_bytes(blob[: len(blob) // 2])
        return
    ck = copy.deepcopy(shipped())
    if kind == "format":
        ck["format"] = "someone_else.features"
    elif kind == "version":
        ck["version"] = 99
    elif kind == "missing":
        del ck["noise_var"]
    elif kind == "shape":
        ck["prior"]["mean"] = ck["prior"]["mean"][:, :3].clone()
    elif kind == "nan":
        ck["prior"]["mean"][0, 1] = float("nan")
    elif kind == "code":
        ck["training"]["payload"] = CodeCarrier(marker)
    torch.save(ck, path)


@pytest.mark.slow
@pytest.mark.parametrize("kind, needle", [
    ("truncated", "truncated"),
    ("format", "wrong format name 'someone_else.features'"),
    ("version", "unsupported checkpoint version 99"),
    ("missing", "missing key 'noise_var'"),
    ("shape", "wrong shape for 'prior.mean': expected (1, 4), got (1, 3)"),
    ("nan", "'prior.mean' contains NaN"),
    ("code", "carries code"),
])
def test_bad_checkpoint_exits_1(tmp_path, kind, needle):
    bad = tmp_path / "bad.pt"
    marker = tmp_path / "pwned"
    make_bad(kind, bad, marker)
    if kind == "code":
        # the payload is live: an unrestricted load would run it
        torch.load(bad, weights_only=False)
        assert marker.exists()
        marker.unlink()
    r = run_cli("mountain-car", "--checkpoint", bad, "--theta1", "0.9", "--json", "out.json", cwd=tmp_path)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("metampc: error: ")
    assert needle in lines[0]
    assert str(bad) in lines[0] or "bad.pt" in lines[0]
    assert not (tmp_path / "out.json").exists() and not (tmp_path / "out.json.tmp").exists()
    assert "wrote" not in r.stdout
    assert not marker.exists()


@pytest.mark.slow
def test_truncated_legacy_format_checkpoint_exits_1(tmp_path):
    legacy = tmp_path / "legacy.pt"
    torch.save(shipped(), legacy, _use_new_zipfile_serialization=False)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(legacy.read_bytes()[: legacy.stat().st_size // 2])
    r = run_cli("mountain-car", "--checkpoint", bad, "--theta1", "0.9", "--json", "out.json", cwd=tmp_path)
    assert "Traceback" not in r.stderr
    assert r.returncode == 1 and "truncated" in r.stderr
    assert not (tmp_path / "out.json").exists()


def test_shipped_checkpoint_is_valid():
    """The bad files above are built from this one: it must pass, or the tests prove nothing."""
    model = feature_model_from_checkpoint(load_checkpoint(SHIPPED_CKPT))
    assert model.meta["method"] == "mmpc" and model.num_features == 4 and model.output_dim == 1


# ----------------------------------------------------------------------------- elbo-landscape

def neg_elbo_by_hand(sigma, prior_var=1.0, noise_var=1e-6, Ts=0.2):
    """−Σ_m log N(y_m | 0, λΦΦᵀ + σ_w²I), φ(p) = −Ts cos(σ p), on the shipped dataset read directly."""
    total = 0.0
    with np.load(SHIPPED_DATA, allow_pickle=False) as z:
        for m in range(int(z["num_tasks"])):
            p, y = z[f"task{m}_X"][:, 0], z[f"task{m}_y"]
            phi = -Ts * np.cos(sigma * p)
            C = prior_var * np.outer(phi, phi) + noise_var * np.eye(len(y))
            total -= multivariate_normal(np.zeros(len(y)), C).logpdf(y)
    return total


def test_elbo_landscape(tmp_path, capsys):
    out = tmp_path / "elbo.json"
    assert main(["elbo-landscape", "--num", "201", "--json", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    d = json.loads(out.read_text())
    sigma, neg = np.array(d["sigma"]), np.array(d["neg_elbo"])
    assert sigma.shape == neg.shape == (201,)
    np.testing.assert_allclose(sigma, np.linspace(-5, 5, 201), rtol=0, atol=1e-12)
    assert d["tasks"] == 7 and d["prior_var"] == 1.0 and d["noise_std"] == 0.001
    # the paper's figure: two minima at ±3, the true frequency (cos is even)
    lowest = sorted(sigma[np.argsort(neg)[:2]])
    assert lowest[0] == pytest.approx(-3, abs=0.05) and lowest[1] == pytest.approx(3, abs=0.05)
    assert d["argmin_negative"] == pytest.approx(-3, abs=0.05)
    assert d["argmin_positive"] == pytest.approx(3, abs=0.05)
    np.testing.assert_allclose(neg, neg[::-1], rtol=1e-9)
    # the values against the Gaussian marginal likelihood computed independently
    for i in (0, 60, 100, 160, 170, 200):
        assert neg[i] == pytest.approx(neg_elbo_by_hand(sigma[i]), rel=1e-7)
    assert neg[160] < neg[100] - 100  # a deep minimum, not a flat landscape


# ----------------------------------------------------------------------------- meta-train

@pytest.mark.slow
def test_meta_train_cosine_recovers_frequency(tmp_path):
    ckpt, summary = tmp_path / "x.pt", tmp_path / "y.json"
    assert main(["meta-train", "--method", "cosine", "--quiet", "--out", str(ckpt), "--json", str(summary)]) == 0
    ck = load_checkpoint(ckpt)
    assert ck["method"] == "cosine" and ck["basis"]["kind"] == "cosine" and ck["num_features"] == 1
    assert abs(abs(ck["basis"]["omega"]) - 3.0) < 0.05
    model = feature_model_from_checkpoint(ck)
    # each training task's α is its slope θ1, so the task-moments prior mean is their average, 0.45
    assert model.prior_mean[0, 0] == pytest.approx(np.mean([0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6]), abs=0.01)
    assert 0.5e-6 < model.noise_var[0] < 2e-6  # σ_w² = 1e-6
    s = json.loads(summary.read_text())
    assert s["method"] == "cosine" and s["features"] == 1 and s["seed"] == 0 and s["out"] == str(ckpt)
    assert s["steps"] == int(ck["training"]["steps"]) > 0
    assert s["final_loss"] == pytest.approx(float(ck["training"]["final_loss"]))


def assert_same(a, b, where="", rtol=0.0):
    """``a`` and ``b`` hold the same keys, types and values: tensors equal to the bit
    (``rtol=0``) or within ``rtol`` relative to their largest entry."""
    if torch.is_tensor(a):
        assert torch.is_tensor(b) and a.dtype == b.dtype and a.shape == b.shape, where
        if rtol == 0.0 or not torch.is_floating_point(a):
            assert torch.equal(a, b), f"{where} differs"
        else:
            scale = float(torch.max(torch.abs(b))) or 1.0
            err = float(torch.max(torch.abs(a - b))) / scale
            assert err <= rtol, f"{where} differs by {err:.2g} relative"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {set(a) ^ set(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}", rtol)
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]", rtol)
    elif isinstance(a, float) and rtol:
        assert type(b) is float and abs(a - b) <= rtol * max(abs(b), 1e-300), f"{where}: {a!r} != {b!r}"
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


@pytest.mark.slow
def test_meta_train_mmpc_reproduces_shipped_checkpoint(tmp_path):
    """The documented command gives the shipped weights: bit for bit run to run on one machine,
    and to round-off against the shipped file (made on another CPU, whose floating-point kernels
    may differ in the last bits; see docs/results.md)."""
    runs = []
    for name in ("X.pt", "Y.pt"):
        out = tmp_path / name
        r = run_cli("meta-train", "--method", "mmpc", "--features", "4", "--seed", "0", "--out", out,
                    "--quiet", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert "Traceback" not in r.stderr
        runs.append(torch.load(out, weights_only=True))
    new, again, ref = runs[0], runs[1], shipped()
    for ck in (new, again, ref):
        assert isinstance(ck["training"]["seconds"], float)
        del ck["training"]["seconds"]
    assert_same(new, again)
    assert_same(new, ref, rtol=1e-8)
    assert float(ref["training"]["final_loss"]) < float(ref["training"]["initial_loss"])

def test_races_default_to_the_real_time_iteration():
    """The main job and evaluations race with RTI unless told otherwise (issue 16: SNOPT's warm
    solves miss the 30 Hz period on the learned tire); the mountain-car MPC keeps SNOPT."""
    from metampc_drake.cli import build_parser
    from metampc_drake.cli.race import evaluation_settings, race_config
    from metampc_drake.experiments.race_config import RaceConfig
    parser = build_parser()
    assert race_config(parser.parse_args(["race"])).mpcc.solver == "rti"
    assert evaluation_settings(parser.parse_args(["evaluate", "--out", "x"])).mpcc.solver == "rti"
    assert race_config(parser.parse_args(["race", "--solver", "snopt"])).mpcc.solver == "snopt"
    assert parser.parse_args(["mountain-car"]).solver == "snopt"
    assert RaceConfig().mpcc.solver == "rti" and RaceConfig().mpcc.is_rti


def test_rti_races_take_the_fast_backends_where_installed(monkeypatch):
    """The settings that name no QP solver or model backend take the Riccati QP and the compiled
    model where numba is installed, PIQP where only it is, and Clarabel/numpy without either (the
    fast extra is optional); a named choice is kept."""
    import importlib.util

    from metampc_drake import compiled
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.experiments.race_config import RaceConfig
    pytest.importorskip("piqp")
    pytest.importorskip("numba")
    real = importlib.util.find_spec
    for missing, expected in ((set(), ("riccati", "numba")), ({"piqp"}, ("riccati", "numba")),
                              ({"numba"}, ("piqp", "numpy")), ({"piqp", "numba"}, ("clarabel", "numpy"))):
        fake = (lambda name, *a: None if name in missing else real(name, *a))
        monkeypatch.setattr(importlib.util, "find_spec", fake)
        monkeypatch.setattr(compiled, "find_spec", fake)
        s = RaceConfig().mpcc
        assert (s.rti.qp_solver, s.model_backend) == expected, missing
    monkeypatch.setattr(importlib.util, "find_spec", real)
    monkeypatch.setattr(compiled, "find_spec", real)
    assert MpccSettings(model_backend="numpy", rti={"qp_solver": "clarabel"}).model_backend == "numpy"


def test_the_band_sets_the_margin_from_the_narrowest_half_width(tmp_path):
    """``RaceConfig.band`` B keeps the car's centre within B of the centre line: margin = the
    track's narrowest half width − B, at least the MPCC's 0.03 m. On concentric circles of half
    width w the margin is w − B in closed form; on the paper track it matches a brute-force minimum
    of the half widths; the race's MPCC takes it with the speed bound, and the command line passes both."""
    import numpy as np

    from metampc_drake.cli import build_parser
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.experiments.race_config import RaceConfig
    from metampc_drake.models.track import Track
    th = np.linspace(0.0, 2 * np.pi, 400, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    circle = {"X": 1.5 * c, "Y": 1.5 * s, "X_i": 1.3 * c, "Y_i": 1.3 * s, "X_o": 1.7 * c, "Y_o": 1.7 * s}
    path = tmp_path / "circle.json"
    path.write_text(json.dumps({k: v.tolist() for k, v in circle.items()}))
    track = Track.from_orca_json(path)
    assert MpccSettings(band=0.14).edge_distance(track) == pytest.approx(0.2 - 0.14, abs=1e-6)
    assert MpccSettings(band=0.19).edge_distance(track) == MpccSettings().edge_margin  # at least the edge margin
    assert MpccSettings(band=None).edge_distance(track) == MpccSettings().edge_margin
    paper = Track.paper()
    grid = np.linspace(0.0, paper.length, 200_000, endpoint=False)
    narrowest = min(float(w.min()) for w in paper.half_widths(grid))
    config = RaceConfig()
    assert config.mpcc.edge_distance(paper) == pytest.approx(narrowest - config.mpcc.band, abs=1e-5)
    assert config.mpcc.bounds.v_max == 3.5
    assert (config.mpcc.band, config.describe_mpcc(paper)["band_m"]) == (0.14, 0.14)
    from metampc_drake.cli.race import race_config
    args = build_parser().parse_args(["race", "--set", "mpcc.band=none", "--set", "mpcc.bounds.v_max=4"])
    assert (race_config(args).mpcc.band, race_config(args).mpcc.bounds.v_max) == (None, 4.0)
    for path, bad in (("band", 0.0), ("band", float("nan")), ("bounds.v_max", -1.0)):
        with pytest.raises(ValueError, match=path):
            MpccSettings().set(path, bad)

"""One backend switch obeyed by every kernel (``metampc_drake.compiled``): on the numpy backend a
race runs no numba code at all (a process where numba cannot be imported races it, to the same
floats as an in-process numpy race), and the switch is scoped (``using``) and refuses what cannot run."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from metampc_drake import compiled

RACE = r"""
import json, sys
if sys.argv[1] == "blocked":
    sys.modules["numba"] = None  # any numba import now raises
from metampc_drake import compiled
from metampc_drake.data import SHIPPED, data_path
from metampc_drake.experiments import race as exp
from metampc_drake.experiments.race_config import RaceConfig
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
assert compiled.available() == (sys.argv[1] != "blocked")
model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["race-car"]["mmpc"])))
config = RaceConfig(laps=1, time_limit=1.0, mpcc={"horizon": 12, "model_backend": "numpy", "rti": {"qp_solver": "piqp"}})
result, run = exp.race("mmpc", config, model=model)
print(json.dumps({"state": run["state"].tolist(), "alpha": run["alpha_mean"].tolist(),
                  "ref": run["reference"]["state"].tolist(), "backend": compiled.backend()}))
"""


@pytest.mark.slow
def test_the_numpy_backend_runs_no_numba_code():
    """MMPC's race (its MPCC, the tire estimator, the plant, the track, the reference race) on the
    numpy backend completes in a process where numba cannot be imported, with the floats of the
    same race where numba is installed (the backend decides what runs, not the installation)."""
    pytest.importorskip("piqp")
    out = {}
    for mode in ("blocked", "installed"):
        r = subprocess.run([sys.executable, "-c", RACE, mode], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        out[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["blocked"]["backend"] == "numpy"
    for key in ("state", "alpha", "ref"):
        a, b = np.array(out["blocked"][key]), np.array(out["installed"][key])
        assert a.shape == b.shape and a.size > 100
        assert a.tobytes() == b.tobytes(), key


def test_the_switch_is_scoped_and_refuses_what_cannot_run(monkeypatch):
    before = compiled.backend()
    with compiled.using("numpy"):
        assert compiled.backend() == "numpy" and compiled.twin("track") is None
        with compiled.using(None):  # the default again
            assert compiled.backend() == compiled.default_backend()
        assert compiled.backend() == "numpy"
    assert compiled.backend() == before
    with pytest.raises(ValueError, match="unknown backend 'jax'"):
        compiled.set_backend("jax")
    monkeypatch.setattr(compiled, "available", lambda: False)
    assert compiled.default_backend() == "numpy"
    with pytest.raises(RuntimeError, match="pip install numba"):
        compiled.set_backend("numba")


def test_an_mpcc_solve_and_a_race_run_on_their_settings_backend(monkeypatch):
    """An MPCC of model_backend numpy solves with every kernel on numpy (the process on numba), and
    restores the process's backend after the solve."""
    pytest.importorskip("numba")
    from metampc_drake.control.mpcc import ground_truth_mpcc
    from metampc_drake.models.tires import base_tire_pair
    from metampc_drake.models.track import Track
    seen = []
    real = compiled.twin
    monkeypatch.setattr(compiled, "twin", lambda name: (seen.append((name, compiled.backend())), real(name))[1])
    track = Track.paper()
    mpcc, alpha = ground_truth_mpcc(track, base_tire_pair(), horizon=8, model_backend="numpy", rti={"qp_solver": "piqp"})
    x0 = np.array([*track.position(0.2), float(track.heading(0.2)), 1.0, 0.0, 0.0])
    with compiled.using("numba"):
        sol, _ = mpcc.solve(x0, alpha)
        assert compiled.backend() == "numba"
    assert sol.success and seen and all(b == "numpy" for _, b in seen)

"""The cold-start memo of ``metampc evaluate`` (``control/mpcc/cold_starts.py``): a realization whose
controllers take their first cold start from the memo gives the same figures, to the bit, as one
that computes them; the key tells different problems apart."""

from __future__ import annotations

import numpy as np
import pytest

from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.control.mpcc.cold_starts import ColdStartMemo
from metampc_drake.experiments.race_config import UNSEEN_TIRE
from metampc_drake.experiments import evaluate as ev
from metampc_drake.models import tires as tr
from metampc_drake.models.track import Track


def _without_timing(result):
    for figures in result["methods"].values():
        figures.pop("timing")
    return result


@pytest.mark.parametrize("backends", [("clarabel", "numpy"), ("piqp", "numba"), ("riccati", "numba")])
def test_a_memo_hit_is_the_computation(monkeypatch, backends):
    """Seed 1 raced with a fresh memo (every cold start computed) and after seed 0 filled it (every
    cold start a hit): the same per-method figures and logged paths, with Drake's Clarabel and with
    PIQP (a solver instance with state: set up afresh after a cold start)."""
    qp_solver, model_backend = backends
    if qp_solver != "clarabel":
        pytest.importorskip(qp_solver if qp_solver == "piqp" else "numba")
        pytest.importorskip("numba")
    config = ev.make_config(["ground-truth", "mmpc"], tire=UNSEEN_TIRE, time_limit=0.6,
                            mpcc={"solver": "rti", "model_backend": model_backend, "rti": {"qp_solver": qp_solver}})
    monkeypatch.setattr(ev, "_COLD_STARTS", ColdStartMemo())
    computed = _without_timing(ev.realization(config, 1))
    assert ev._COLD_STARTS.hits == 0 and ev._COLD_STARTS.misses == 2
    memo = ColdStartMemo()
    monkeypatch.setattr(ev, "_COLD_STARTS", memo)
    ev.realization(config, 0)
    from_memo = _without_timing(ev.realization(config, 1))
    assert memo.hits == 2 and memo.misses == 2
    assert from_memo == computed


def test_the_key_tells_problems_apart():
    track = Track.paper()
    base = tr.base_tire_pair()
    m1, a1 = ground_truth_mpcc(track, base, horizon=8, solver="rti")
    m2, _ = ground_truth_mpcc(track, base, horizon=8, solver="rti")
    m3, a3 = ground_truth_mpcc(track, tr.TirePair(base.front, tr.PacejkaTire(4.0, 1.2, 0.25)), horizon=8, solver="rti")
    m4, _ = ground_truth_mpcc(track, base, horizon=9, solver="rti")
    x0 = np.array([0.15, -1.05, 0.0, 0.05, 0.0, 0.0])
    key = ColdStartMemo.key
    assert key(m1, x0, a1) == key(m2, x0, a1)  # the same problem built twice
    assert key(m1, x0, a1) != key(m3, x0, a3)  # another tire
    assert key(m1, x0, a1) != key(m4, x0, a1)  # another horizon
    assert key(m1, x0, a1) != key(m1, x0 + [0, 0, 0, 1e-12, 0, 0], a1)  # another state
    assert key(m1, x0, a1) != key(m1, x0, np.asarray(a1) + 1e-9)  # other weights

"""A memo of MPCC cold starts shared by the controllers of one process (``Mpcc.cold_start_memo``).

In a Monte Carlo evaluation every realization starts a controller from the same state with the
same prior weights; only the process noise, which acts after the first solve, differs.  The first
cold start (1–4 s of NLP, a third of a realization) is then the same computation every time: the
memo keeps its answer, and the state the controller's next step reads from it (the RK4 substeps
that :func:`~.guesses.shift` propagates the last stage with), and hands out copies.  It is keyed on everything that cold start reads (the
strategy and its options, the settings, the car, the tire features, the track, the measured
state, the weights and their covariance), so a hit is the same floats as a recomputation; only a
controller's first cold start is memoized (a later one follows a failure mid-race).
"""

from __future__ import annotations

import copy
import hashlib
import pickle

import numpy as np

__all__ = ["ColdStartMemo"]


class ColdStartMemo:
    """``key(mpcc, x0, alpha)``, ``get(key)`` (copies of ``(sol, z, substeps)``, or None) and
    ``put(key, sol, z, substeps)``; ``hits`` and ``misses`` count the lookups."""

    def __init__(self):
        self._store = {}
        self.hits = self.misses = 0

    @staticmethod
    def key(mpcc, x0, alpha) -> str:
        s = mpcc.strategy
        t = mpcc.track
        cov = None if mpcc.alpha_cov is None else [np.asarray(c) for c in mpcc.alpha_cov]
        parts = (type(s).__module__, type(s).__qualname__, sorted(s.solver_options.items()), mpcc.settings,
                 mpcc.params, mpcc.model.features_front, mpcc.model.features_rear,
                 (t.name, t.centre, t.inner, t.outer), np.asarray(x0, float), np.asarray(alpha, float), cov)
        return hashlib.sha256(pickle.dumps(parts, protocol=4)).hexdigest()

    def get(self, key):
        hit = self._store.get(key)
        if hit is None:
            self.misses += 1
            return None
        self.hits += 1
        return copy.deepcopy(hit)

    def put(self, key, sol, z, substeps: int) -> None:
        self._store[key] = copy.deepcopy((sol, z, int(substeps)))

"""The compiled twin of :func:`metampc_drake.control.mpcc.guesses.clip_guess_inputs` (numba): the
guess's inputs clipped to the bounds and rate bounds, stage after stage, with Python's min/max
(NaN included); the same floats (tested)."""

from __future__ import annotations


import numba as nb


@nb.njit(cache=True)
def _pymax(a, b):
    return b if b > a else a  # Python's max(a, b), NaN included


@nb.njit(cache=True)
def _pymin(a, b):
    return b if b < a else a  # Python's min(a, b)


@nb.njit(cache=True)
def clip_guess_inputs(U, lim, pT, pd, dT, dd, T_min, T_max, out):
    """:func:`.guesses.prepare_guess`'s sequential clipping of the planned inputs U (N, 2) into
    out (N, 2): each input within its rate bound of the previous one (``pT``, ``pd`` before the
    first), the torque within [T_min, T_max] and the steering within ±lim[k]; Python's min/max."""
    for k in range(U.shape[0]):
        lk = lim[k]
        pT = _pymin(_pymax(_pymin(_pymax(U[k, 0], pT - dT), pT + dT), T_min), T_max)
        pd = _pymin(_pymax(_pymin(_pymax(U[k, 1], pd - dd), pd + dd), -lk), lk)
        out[k, 0] = pT
        out[k, 1] = pd

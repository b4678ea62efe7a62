"""Shared test configuration: the fast tier guard.

Two tiers: ``python -m pytest -m "not slow"`` runs the fast tier (unit and system tests, about a
minute), ``python -m pytest`` runs everything; a test that starts a subprocess, a notebook, a
browser or a Dask cluster, races a full lap or takes several seconds is ``@pytest.mark.slow``.
A fast-tier test whose own code (the test or the package, not a library it calls) starts a
subprocess fails, so that a missing marker shows up at once.
"""

import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


def _started_by_project(frame) -> bool:
    """Is the first caller outside ``subprocess`` a test file or a ``metampc_drake`` module?"""
    while frame is not None and frame.f_globals.get("__name__") == "subprocess":
        frame = frame.f_back
    if frame is None:
        return False
    module = frame.f_globals.get("__name__") or ""
    return module.split(".")[0] == "metampc_drake" or Path(frame.f_code.co_filename).resolve().parent == TESTS


@pytest.fixture(autouse=True)
def _fast_tier_starts_no_subprocess(request, monkeypatch):
    if request.node.get_closest_marker("slow") is not None:
        return
    popen_init = subprocess.Popen.__init__

    def guarded(self, *args, **kwargs):
        if _started_by_project(sys._getframe(1)):
            pytest.fail(f"{request.node.nodeid} starts a subprocess: mark it @pytest.mark.slow", pytrace=False)
        popen_init(self, *args, **kwargs)

    monkeypatch.setattr(subprocess.Popen, "__init__", guarded)

"""Monte Carlo results that prove what they are (issue 17): each result file carries its seed, the
method list and the SHA-256 of the canonical ``config.json``; on resume a file that does not prove
its realization is recomputed and counted, never counted in the summary; results without a
``config.json`` are refused; pool workers end with their parent, even after a SIGKILL.

The races are replaced by a stand-in realization (the bookkeeping is what is tested; the real
races are in tests/test_evaluate.py), except for the SIGKILL test, which needs real processes.
"""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from metampc_drake.cli import main
from metampc_drake.experiments.race_config import UNSEEN_TIRE
from metampc_drake.experiments import evaluate as ev

QUICK = dict(tire=UNSEEN_TIRE, time_limit=1.5, mpcc={"solver": "rti", "horizon": 10})
METHODS = ["ground-truth", "nominal"]


def stand_in(config, seed):
    """What :func:`ev.realization` returns, with figures that name their seed."""
    figs = {}
    for m in config["methods"]:
        figs[m] = {"completed": True, "crashed": False, "lap_time_s": 4.0 + seed, "max_boundary_violation_m": 0.0,
                   "solver_failures": 0, "solves": 100, "timing": {"solve_ms": {"median": 1.0}},
                   "rmse_vs_ground_truth": None if m == "ground-truth" else 0.01 * (seed + 1),
                   "rmse_vs_ground_truth_time": None if m == "ground-truth" else 0.02,
                   "path": {"X": [0.0], "Y": [0.0], "s": [0.0], "e_c": [0.0]}}
    return {"seed": int(seed), "methods": figs}


@pytest.fixture
def computed(monkeypatch):
    """Replace the races; returns the list of seeds actually computed."""
    seeds = []

    def realization(config, seed):
        seeds.append(seed)
        return stand_in(config, seed)
    monkeypatch.setattr(ev, "realization", realization)
    return seeds


@pytest.fixture(scope="module")
def config():
    return ev.make_config(METHODS, **QUICK)


def result_file(out, seed):
    return out / ev.RESULTS / f"seed_{seed:06d}.json"


def test_result_files_carry_seed_methods_and_the_hash_of_config_json(tmp_path, config, computed):
    out = tmp_path / "ev"
    ev.evaluate(config, 2, out, progress=False, plot=False)
    canonical = json.dumps(json.loads((out / "config.json").read_text()), sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(canonical.encode()).hexdigest()
    for seed in (0, 1):
        payload = json.loads(result_file(out, seed).read_text())
        assert payload["seed"] == seed
        assert payload["provenance"] == {"config_sha256": digest, "methods": METHODS}
    assert computed == [0, 1]


def _tamper(out, config):
    """Five result files: four that do not prove their realization, one of an earlier version
    (no provenance) that does."""
    good = {s: json.loads(result_file(out, s).read_text()) for s in range(5)}
    result_file(out, 0).write_text(json.dumps(good[1]))  # seed 1's figures under seed 0's name
    wrong_hash = dict(good[1], provenance={"config_sha256": "0" * 64, "methods": METHODS})
    result_file(out, 1).write_text(json.dumps(wrong_hash))  # another configuration's
    fewer = dict(good[2], methods={"nominal": good[2]["methods"]["nominal"]})
    result_file(out, 2).write_text(json.dumps(fewer))
    broken = json.loads(json.dumps(good[3]))
    broken["methods"]["nominal"]["rmse_vs_ground_truth"] = "0.01"  # a string where a number belongs
    result_file(out, 3).write_text(json.dumps(broken))
    legacy = {"seed": 4, "methods": good[4]["methods"]}  # as written before the provenance existed
    result_file(out, 4).write_text(json.dumps(legacy))
    return good


def test_resume_recomputes_files_that_do_not_prove_their_realization_and_says_so(tmp_path, config, computed):
    out = tmp_path / "ev"
    ev.evaluate(config, 5, out, progress=False, plot=False)
    good = _tamper(out, config)
    todo, refused = ev.audit_results(out, config, 5)
    assert todo == [0, 1, 2, 3]
    assert refused[0] == "its seed 1 is not the file's 0"
    assert refused[1] == "its configuration hash is not this evaluation's"
    assert refused[2] == "its methods are not this evaluation's"
    assert refused[3].startswith("method 'nominal': 'rmse_vs_ground_truth' is not a finite number")
    # the summary never counts them (seed 1's figures are not counted twice) and does not crash
    partial = ev.summarize(out, config, 5)
    assert partial["methods"]["nominal"]["n"] == 1 and partial["methods"]["nominal"]["values"] == [0.05]
    computed.clear()
    said = []
    summary = ev.evaluate(config, 5, out, progress=False, plot=False, log=said.append)
    assert computed == [0, 1, 2, 3] and summary["computed"] == 4
    assert len(said) == 1 and said[0].startswith("evaluate: recomputing 4 result file(s) that do not prove")
    assert "1 × its seed 1 is not the file's 0" in said[0]
    assert summary["methods"]["nominal"]["values"] == [0.01, 0.02, 0.03, 0.04, 0.05]
    for s in range(4):
        assert json.loads(result_file(out, s).read_text()) == good[s]
    assert "provenance" not in json.loads(result_file(out, 4).read_text())  # accepted as it was


def test_results_without_config_json_are_refused(tmp_path, config, computed, capsys):
    out = tmp_path / "ev"
    ev.evaluate(config, 1, out, progress=False, plot=False)
    (out / "config.json").unlink()
    other = ev.make_config(METHODS, **dict(QUICK, tire=(3.5, 1.1, 0.21)))
    with pytest.raises(ev.EvaluationError, match="has results but no config.json"):
        ev.evaluate(other, 1, out, progress=False, plot=False)
    assert not (out / "config.json").exists()
    code = main(["evaluate", "--out", str(out), "--methods", ",".join(METHODS), "--solver", "rti",
                 "--set", "mpcc.horizon=10", "--set", "time_limit=1.5", "--realizations", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and err.startswith("metampc: error: ") and "has results but no config.json" in err
    assert err.count("\n") == 1 and computed == [0]


def test_a_config_json_swapped_for_another_does_not_relabel_results(tmp_path, config, computed):
    """Results of one tire under another tire's config.json: their hash betrays them."""
    out = tmp_path / "ev"
    ev.evaluate(config, 2, out, progress=False, plot=False)
    other = ev.make_config(METHODS, **dict(QUICK, tire=(3.5, 1.1, 0.21)))
    (out / "config.json").write_text(json.dumps(other))
    computed.clear()
    ev.evaluate(other, 2, out, progress=False, plot=False, log=lambda m: None)
    assert computed == [0, 1]


def test_a_result_path_that_is_not_a_file_is_refused(tmp_path, config, computed):
    out = tmp_path / "ev"
    ev.prepare_directory(out, config)
    result_file(out, 0).mkdir()
    with pytest.raises(ev.EvaluationError, match="not a regular file"):
        ev.evaluate(config, 1, out, progress=False, plot=False)


@pytest.mark.parametrize("payload, why", [
    ([1, 2], "not an object"),
    ({"seed": "0", "methods": {}}, "its seed '0' is not the file's 0"),
    ({"seed": True, "methods": {}}, "its seed True"),
    ({"seed": 0.0, "methods": {}}, "its seed 0.0"),
    ({"seed": 0, "methods": None}, "its methods are not"),
])
def test_check_result_refuses_malformed_payloads(config, payload, why):
    assert ev.check_result(payload, config, 0).startswith(why)


def test_check_result_refuses_malformed_figures(config):
    for key, value in (("completed", 1), ("lap_time_s", float("nan")), ("solves", -1), ("solver_failures", 1.5),
                       ("path", None), ("max_boundary_violation_m", "0")):
        payload = stand_in(config, 0)
        payload["methods"]["nominal"][key] = value
        assert ev.check_result(payload, config, 0).startswith("method 'nominal'"), key
    assert ev.check_result(stand_in(config, 0), config, 0) is None


def _alive(pid):
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_end_when_the_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import time
        from metampc_drake.experiments import evaluate as ev
        if __name__ == "__main__":
            pool = ev.process_pool(2)
            for f in [pool.submit(time.sleep, 1.0) for _ in range(2)]:
                f.result()
            print(" ".join(str(p) for p in pool._processes), flush=True)
            time.sleep(600)
    """))
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = []
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in workers)
    finally:
        parent.kill()
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)

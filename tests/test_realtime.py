"""Issue 16 (real time): whether a controller kept its control period, from the logged solve times."""

import numpy as np
import pytest

from metampc_drake.analysis.metrics import over_budget, solve_times


def _log(ms, repeat):
    """A synthetic ``solve_stats`` log: solve i (ms[i]) held for repeat[i] samples, after two
    samples before any solve."""
    rows = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 2
    for i, (t, r) in enumerate(zip(ms, repeat)):
        rows += [[t, 1.0, 0.0, float(i + 1), 0.0, 3.0]] * r
    return np.array(rows)


def test_over_budget_counts_each_warm_solve_once_against_the_period():
    ms = [120.0, 10.0, 33.0, 34.0, 5.0, 40.0, 33.4, 1.0]
    stats = _log(ms, [1, 3, 1, 2, 1, 1, 1, 4])  # repeated samples must not weigh a solve more
    assert solve_times(stats).tolist() == ms
    out = over_budget(stats, 1.0 / 30.0)  # 33.33 ms: the first (cold) 120 apart; 34, 40, 33.4 exceed it
    assert out == {"over_budget_steps": 3, "over_budget_share": 3 / 7, "first_solve_over_period": True}
    assert over_budget(stats, 0.2) == {"over_budget_steps": 0, "over_budget_share": 0.0,
                                       "first_solve_over_period": False}
    assert over_budget(stats[:3], 1.0 / 30.0) == {"over_budget_steps": 0, "over_budget_share": None,
                                                  "first_solve_over_period": True}  # one solve: no warm step
    assert over_budget(stats[:2], 1.0 / 30.0) == {"over_budget_steps": 0, "over_budget_share": None,
                                                  "first_solve_over_period": None}


@pytest.mark.slow
def test_race_reports_the_over_budget_share_and_evaluate_does_not(capsys):
    from metampc_drake.cli.race import print_race
    from metampc_drake.experiments import race as exp
    from metampc_drake.experiments.evaluate import race_figures
    from metampc_drake.experiments.race_config import RaceConfig
    config = RaceConfig(laps=1, time_limit=0.5, mpcc={"solver": "rti", "horizon": 8})
    result, run = exp.race("ground-truth", config)
    ms = run["solve_stats"][run["solve_stats"][:, 3] > 0, 0]  # one sample per solve at 30 Hz
    assert result["over_budget_steps"] == int(np.sum(ms[1:] > 1e3 / 30))  # the warm steps
    assert result["over_budget_share"] == pytest.approx(result["over_budget_steps"] / (ms.size - 1))
    assert result["first_solve_ms"] == ms[0] and result["solve_ms"]["max"] == ms[1:].max()
    print_race(result, config.load_track(), 1)
    assert f"over the 33.3 ms control period" in capsys.readouterr().out
    # the per-realization results of `metampc evaluate` (compared bit for bit) stay as they are
    fig = race_figures(config.load_track(), run, None, 0.0)
    assert not any(k.startswith("over_budget") for k in fig)

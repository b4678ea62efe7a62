"""docs/your_own_system.md: the walk-through's code blocks run as written, in order (its ```python
blocks in one namespace, its ```bash lines as `metampc` commands of this interpreter), in a fresh
folder; and the number of lines of user code the page states is the number its blocks hold."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "your_own_system.md"


def walkthrough_blocks():
    """(language, code) of every fenced block of the walk-through section, in order."""
    text = DOC.read_text(encoding="utf-8")
    section = text.split("## The walk-through", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^```(python|bash)\n(.*?)^```$", section, flags=re.S | re.M)


def user_lines(blocks) -> int:
    """Lines that are neither blank nor only a comment (a statement continued on the next line counts
    as the lines it takes)."""
    return sum(1 for _, code in blocks for line in code.splitlines()
               if line.strip() and not line.strip().startswith("#"))


def test_walkthrough_states_its_lines_of_user_code():
    blocks = walkthrough_blocks()
    assert [lang for lang, _ in blocks].count("python") == 3 and [lang for lang, _ in blocks].count("bash") == 1
    stated = re.search(r"That is (\d+) lines of user code", DOC.read_text(encoding="utf-8"))
    assert stated and int(stated.group(1)) == user_lines(blocks)


@pytest.mark.slow
def test_walkthrough_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    namespace = {"__name__": "__tutorial__"}
    for lang, code in walkthrough_blocks():
        if lang == "python":
            exec(compile(code, str(DOC), "exec"), namespace)
            continue
        for line in code.splitlines():
            argv = shlex.split(line, comments=True)
            if not argv:
                continue
            assert argv[0] == "metampc"
            r = subprocess.run([sys.executable, "-m", "metampc_drake", *argv[1:]], capture_output=True, text=True,
                               timeout=600)
            assert r.returncode == 0, r.stderr
    out = capsys.readouterr().out
    m = re.search(r"θ = (-?\d+\.\d+) rad after 2 s, median solve (\d+) ms", out)
    assert m, out
    # the learned MPC swung the heavier, more damped pendulum up and holds it near upright
    assert abs(float(m.group(1)) - 3.1416) < 0.3
    run = namespace["run"]
    assert run["alpha_mean"].shape == (40, 8) and (run["solve_stats"][:, 1] == 1).all()

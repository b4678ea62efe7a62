"""The README's Python example runs as written (its one ```python block, in a fresh interpreter).

It builds the race diagram with the ground-truth MPCC and simulates one second, so it is slow.
"""

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks(text: str) -> list:
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.S | re.M)


def test_readme_has_one_python_example():
    assert len(python_blocks(README.read_text(encoding="utf-8"))) == 1


@pytest.mark.slow
def test_readme_python_example_runs():
    (code,) = python_blocks(README.read_text(encoding="utf-8"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    # the car has left the start line and stayed within the MPCC's band (it prints what it drove)
    m = re.fullmatch(r"(\d+\.\d+) m in 1 s, top speed (\d+\.\d+) m/s, (\d+\.\d+) mm beyond the band\n",
                     r.stdout)
    assert m, r.stdout
    distance, top_speed, violation_mm = map(float, m.groups())
    assert 0.5 < distance < 5.0 and 0.5 < top_speed < 5.0 and violation_mm < 30.0

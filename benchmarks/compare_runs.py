"""Compare two runs bit for bit, wall-clock timing aside.

A refactoring must leave every simulated figure unchanged to the bit; only solve and wall times
may differ.  This script checks that for two ``metampc evaluate --out DIR`` directories (the set
of seeds, ``config.json``, every ``results/seed_*.json`` and ``summary.json``, without ``timing``
and the run's wall time / workers / engine) or two ``metampc bench --json`` files (every solver's
laps, violation, failures, steps, without the ``*_ms`` / wall / rate / BLR / meta-training
times).  Floats are equal when their bits are (NaN equals NaN; 0.0 differs from -0.0); values of
different JSON types (1 and 1.0) differ.  Exit status 0: identical; 1: differences; 2: an input
that is not such a directory or file.

    python benchmarks/compare_runs.py evaluate DIR_A DIR_B
    python benchmarks/compare_runs.py bench A.json B.json [--show 10]
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

# keys whose values are wall-clock measurements or describe where/how a run ran, not what it computed;
# a result file's provenance (the hash of config.json and the method list) repeats what config.json
# and the file's methods say, and is absent from files of earlier versions
EVALUATE_IGNORED = re.compile(r"^(timing|wall_time_s|computed|workers|scheduler|engine|provenance)$")
BENCH_IGNORED = re.compile(r"(_ms|_us)$|wall|timing|real_time_factor|speedup|^solver_build_s$"
                           r"|^meta_train_s$|^machine$")
SEED_FILE = re.compile(r"^seed_\d+\.json$")


class Differences:
    """Collects differences as (path, value A, value B); counts all, keeps the first ``keep``."""

    def __init__(self, keep: int = 10):
        self.keep, self.count, self.first = keep, 0, []

    def add(self, path: str, a, b) -> None:
        self.count += 1
        if len(self.first) < self.keep:
            self.first.append((path, a, b))


MISSING = "<missing>"


def _same_scalar(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return a == b


def compare(a, b, path: str, diffs: Differences, ignored: re.Pattern | None = None) -> None:
    """Record in ``diffs`` every difference between JSON values ``a`` and ``b`` below ``path``."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            if ignored is not None and ignored.search(key):
                continue
            sub = f"{path}{key}" if path.endswith(":") or not path else f"{path}/{key}"
            if key not in b:
                diffs.add(sub, a[key], MISSING)
            elif key not in a:
                diffs.add(sub, MISSING, b[key])
            else:
                compare(a[key], b[key], sub, diffs, ignored)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            diffs.add(f"{path} (length)", len(a), len(b))
        for i, (u, v) in enumerate(zip(a, b)):
            compare(u, v, f"{path}[{i}]", diffs, ignored)
    elif not _same_scalar(a, b):
        diffs.add(path, a, b)


def _load(path: Path):
    return json.loads(path.read_text())


def compare_evaluate(dir_a: Path, dir_b: Path, diffs: Differences) -> list[str]:
    """Compare two evaluation directories; returns one verdict line per file kind."""
    lines = []
    before = diffs.count
    compare(_load(dir_a / "config.json"), _load(dir_b / "config.json"), "config.json:", diffs)
    lines.append(_verdict("config.json", diffs.count - before))

    before = diffs.count
    seeds_a = {p.name for p in (dir_a / "results").iterdir() if SEED_FILE.match(p.name)}
    seeds_b = {p.name for p in (dir_b / "results").iterdir() if SEED_FILE.match(p.name)}
    for name in sorted(seeds_a ^ seeds_b):
        diffs.add(f"results/{name}", "present" if name in seeds_a else MISSING,
                  "present" if name in seeds_b else MISSING)
    for name in sorted(seeds_a & seeds_b):
        compare(_load(dir_a / "results" / name), _load(dir_b / "results" / name), f"results/{name}:",
                diffs, EVALUATE_IGNORED)
    lines.append(_verdict(f"results/seed_*.json ({len(seeds_a)} vs {len(seeds_b)} seeds)",
                          diffs.count - before))

    before = diffs.count
    sa, sb = dir_a / "summary.json", dir_b / "summary.json"
    if sa.exists() or sb.exists():
        if sa.exists() and sb.exists():
            compare(_load(sa), _load(sb), "summary.json:", diffs, EVALUATE_IGNORED)
        else:
            diffs.add("summary.json", "present" if sa.exists() else MISSING,
                      "present" if sb.exists() else MISSING)
        lines.append(_verdict("summary.json", diffs.count - before))
    return lines


def compare_bench(file_a: Path, file_b: Path, diffs: Differences) -> list[str]:
    """Compare two ``metampc bench --json`` files; returns the verdict line."""
    a, b = _load(file_a), _load(file_b)
    compare(a, b, "", diffs, BENCH_IGNORED)
    solvers = sorted(set(a.get("mpcc", {})) | set(b.get("mpcc", {})))
    return [_verdict(f"bench ({len(solvers)} solvers: {', '.join(solvers)})", diffs.count)]


def _short(value, width: int = 60) -> str:
    text = value if value is MISSING else repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def _verdict(what: str, n: int) -> str:
    if n == 0:
        return f"{what}: identical"
    return f"{what}: DIFFERENT ({n} difference{'' if n == 1 else 's'})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="compare_runs.py", description=__doc__.split("\n\n")[0])
    p.add_argument("kind", choices=("evaluate", "bench"), help="what A and B are")
    p.add_argument("a", type=Path, help="metampc evaluate --out directory, or metampc bench --json file")
    p.add_argument("b", type=Path, help="the same kind as A")
    p.add_argument("--show", type=int, default=10, help="how many differences to print (default 10)")
    args = p.parse_args(argv)
    for path in (args.a, args.b):
        if args.kind == "evaluate" and not ((path / "config.json").is_file() and (path / "results").is_dir()):
            p.error(f"{path} is not a metampc evaluate --out directory (no config.json and results/)")
        if args.kind == "bench" and not path.is_file():
            p.error(f"{path} is not a file")
    diffs = Differences(keep=args.show)
    run = compare_evaluate if args.kind == "evaluate" else compare_bench
    try:
        lines = run(args.a, args.b, diffs)
    except (OSError, ValueError) as e:  # unreadable file or invalid JSON
        p.error(str(e))
    for line in lines:
        print(line)
    for path, va, vb in diffs.first:
        print(f"  {path}: A {_short(va)}  B {_short(vb)}")
    if diffs.count > len(diffs.first):
        print(f"  ... and {diffs.count - len(diffs.first)} more")
    return 0 if diffs.count == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

"""The README's headline figures are docs/results.md's and benchmarks/README.md's, and the two
results pages stay short. The figures are parsed from the README (its results table and the
sentences that quote the main job, the grip change and the bench) and looked up in the tables of
the page that measured them, so that changing one page without the other fails."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = {"docs/results.md": 250, "benchmarks/README.md": 200}
if not all((ROOT / p).is_file() for p in [*PAGES, "README.md"]):
    pytest.skip(f"no README and results pages beside the tests ({ROOT})", allow_module_level=True)

#: the sections of docs/results.md whose tables the README's results table quotes, by column
RTI_1000 = "### 1000 realizations, RTI"
SNOPT_20 = "### 20 realizations, SNOPT"


def _read(name):
    return (ROOT / name).read_text(encoding="utf-8")


def _section(text, heading):
    """The text from the line ``heading`` to the next heading of the same or a higher level."""
    lines = text.splitlines()
    level = len(heading) - len(heading.lstrip("#"))
    try:
        start = lines.index(heading)
    except ValueError:
        raise AssertionError(f"no heading {heading!r}") from None
    end = next((i for i in range(start + 1, len(lines))
                if re.match(rf"#{{1,{level}}} ", lines[i])), len(lines))
    return "\n".join(lines[start + 1:end])


def _cells(line):
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def _table(text):
    """The first Markdown table of ``text``: {first cell: {column header: cell}}."""
    lines = [ln for ln in text.splitlines()]
    start = next((i for i, ln in enumerate(lines) if ln.startswith("|")), None)
    assert start is not None, "no table"
    block = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        block.append(ln)
    header = _cells(block[0])
    return {cells[0]: dict(zip(header, cells)) for cells in map(_cells, block[2:])}


def _prose(text):
    """``text`` with every run of white space one space (sentences wrap anywhere)."""
    return " ".join(text.split())


def _one(pattern, text, what):
    found = re.findall(pattern, text)
    assert len(found) == 1, f"{what}: expected one match of {pattern!r}, found {found}"
    return found[0]


def headline_mismatches(readme, results, bench):
    """Every README headline figure that its source page does not hold, as a list of messages."""
    out = []
    rti = _table(_section(results, RTI_1000))
    snopt = _table(_section(results, SNOPT_20))
    ours = _table(_section(readme, "## Results"))
    columns = list(next(iter(ours.values())))
    for label, row in ours.items():
        for column, source, key in ((columns[1], rti, "RMSE median [IQR] (mm)"),
                                    (columns[2], snopt, "RMSE median [IQR] (mm)"),
                                    (columns[3], rti, "paper median [IQR] (mm)")):
            if label not in source:
                out.append(f"README row {label!r} is not in docs/results.md's table")
            elif row[column] != source[label].get(key):
                out.append(f"{label!r}, {column!r}: README {row[column]!r}, "
                           f"docs/results.md {source[label].get(key)!r}")
    readme_results = _prose(_section(readme, "## Results"))
    main = _table(_section(results, "## The main job"))
    for name, key in (("main job's RMSE", "first-lap RMSE vs ground truth at equal progress (the headline)"),
                      ("main job's laps", "laps"),
                      ("perfect-model floor (RTI)", "floor: a perfect tire model, RTI")):
        pattern = {"main job's RMSE": r"first-lap RMSE of ([\d.]+ mm) against",
                   "main job's laps": r"The main job \(`metampc race`[^)]*\) completes (2 of 2 laps in [\d.]+ s and [\d.]+ s)",
                   "perfect-model floor (RTI)": r"a perfect tire model in the same configuration scores (\d\.\d+ mm)"}[name]
        value = _one(pattern, readme_results, name)
        if key not in main or main[key]["value"] != value:
            out.append(f"{name}: README {value!r}, docs/results.md {main.get(key, {}).get('value')!r}")
    grip = _prose(_section(results, "## Grip change"))
    for name, pattern, phrase in (
            ("grip change's largest violation", r"band on seeds 0–19 \(at most ([\d.]+ mm)\)", "(at most {})"),
            ("grip change's laps", r"(\d+ of the 40 laps) of seeds 0–19 within 1 %", "{} of seeds 0–19 within 1 %")):
        value = _one(pattern, readme_results, name)
        if phrase.format(value) not in grip:
            out.append(f"{name}: README {value!r} is not in docs/results.md's grip change")
    bench_table = _table(_section(bench, "## `metampc bench`"))
    steps = _one(r"a median step of ([\d.]+) ms, p99 ([\d.]+) ms and ([\d.]+)× real time", readme_results,
                 "main job's bench figures")
    row = bench_table.get("mmpc_rti_riccati (the main job)")
    if row is None:
        out.append("benchmarks/README.md's bench table has no row 'mmpc_rti_riccati (the main job)'")
    else:
        median, _, p99, _ = (v.strip() for v in row["median / p95 / p99 / max (ms)"].split("/"))
        if (median, p99, row["real-time factor"].rstrip("×")) != steps:
            out.append(f"main job's bench figures: README {steps}, benchmarks/README.md "
                       f"{(median, p99, row['real-time factor'])}")
    return out


def test_the_readme_headline_figures_are_the_results_pages_figures():
    assert headline_mismatches(_read("README.md"), _read("docs/results.md"), _read("benchmarks/README.md")) == []


@pytest.mark.parametrize("page, figure", [
    ("README.md", "mmpc_1000"), ("docs/results.md", "mmpc_1000"),
    ("README.md", "main_rmse"), ("docs/results.md", "main_rmse"),
    ("README.md", "bench_median"), ("benchmarks/README.md", "bench_median"),
    ("README.md", "grip_worst"), ("docs/results.md", "grip_worst"),
])
def test_changing_one_page_without_the_other_fails(page, figure):
    """The comparison is not vacuous: one figure changed (its last digit) on one page is reported."""
    texts = {p: _read(p) for p in ("README.md", "docs/results.md", "benchmarks/README.md")}
    rti = _table(_section(texts["docs/results.md"], RTI_1000))
    main = _table(_section(texts["docs/results.md"], "## The main job"))
    bench_row = _table(_section(texts["benchmarks/README.md"], "## `metampc bench`"))["mmpc_rti_riccati (the main job)"]
    value = {"mmpc_1000": rti["MMPC"]["RMSE median [IQR] (mm)"],
             "main_rmse": main["first-lap RMSE vs ground truth at equal progress (the headline)"]["value"],
             "bench_median": bench_row["median / p95 / p99 / max (ms)"].split("/")[0].strip() + " ",
             "grip_worst": "(at most " + _one(r"band on seeds 0–19 \(at most ([\d.]+ mm)\)",
                                              _prose(_section(texts["README.md"], "## Results")), "grip")}[figure]
    changed = re.sub(r"\d(?=\D*$)", lambda m: str((int(m.group()) + 1) % 10), value)
    assert value in texts[page] and changed != value
    texts[page] = texts[page].replace(value, changed)
    assert headline_mismatches(texts["README.md"], texts["docs/results.md"], texts["benchmarks/README.md"])


@pytest.mark.parametrize("page", sorted(PAGES))
def test_the_results_pages_are_short(page):
    lines = _read(page).count("\n")
    assert lines <= PAGES[page], f"{page} has {lines} lines, at most {PAGES[page]}"

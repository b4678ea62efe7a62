"""Track loading at scale and on hostile input (metampc_drake.models.track, track_file, polyline): dense valid
tracks accepted, caps on file size, points and length, each refusal naming the problem, and
the fast geometry checks against brute force."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from metampc_drake.models import polyline
from metampc_drake.models import track as T
from metampc_drake.models.track import (MAX_FILE_BYTES, MAX_LENGTH_M, MAX_POINTS, Track,
                                        TrackError)

R, W = 1.5, 0.15


def circles(n, R=R, w=W, turns=1):
    """Concentric-circle track: centre line and both edges as circles (analytic truth)."""
    th = np.linspace(0.0, 2 * np.pi * turns, n, endpoint=False)
    c, s = np.cos(th), np.sin(th)
    return {"X": R * c, "Y": R * s, "X_i": (R - w) * c, "Y_i": (R - w) * s,
            "X_o": (R + w) * c, "Y_o": (R + w) * s}


def write(tmp_path, data, name="t.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str)
                 else json.dumps({k: np.asarray(v, float).tolist() for k, v in data.items()}))
    return p


# ------------------------------------------------------------------ dense valid tracks
@pytest.mark.parametrize("n", [200, 1000, 3000, pytest.param(10_000, marks=pytest.mark.slow)])
def test_dense_circle_accepted(n, tmp_path):
    """Accepted at any density (main refused 1000 points: a normal through a boundary vertex
    missed both its segments by round-off; and >= 3000: the last points come near the start)."""
    tr = Track.from_orca_json(write(tmp_path, circles(n)))
    assert tr.n_points == n
    # the spline through n points of a circle: length error ~ R h^4, far below 1e-8 here
    assert tr.length == pytest.approx(2 * np.pi * R, rel=1e-8)
    np.testing.assert_allclose(tr._w_left, W, atol=1e-12)
    np.testing.assert_allclose(tr._w_right, W, atol=1e-12)
    wl, wr = tr.half_widths(np.linspace(0.0, tr.length, 777))
    np.testing.assert_allclose(wl, W, atol=1e-12)
    np.testing.assert_allclose(wr, W, atol=1e-12)


# ------------------------------------------------------------------ refusals that name the problem
def test_figure_eight_refused_naming_the_crossing(tmp_path):
    t = np.linspace(0.0, 2 * np.pi, 400, endpoint=False) + 0.01  # no vertex at the crossing
    c = np.column_stack([np.sin(t), np.sin(t) * np.cos(t)])
    eight = {"X": c[:, 0], "Y": c[:, 1], "X_i": 1.1 * c[:, 0], "Y_i": 1.1 * c[:, 1],
             "X_o": 0.9 * c[:, 0], "Y_o": 0.9 * c[:, 1]}
    with pytest.raises(TrackError, match=r"centre line self-intersects \(segments (\d+) and (\d+)\)") as info:
        Track.from_orca_json(write(tmp_path, eight))
    i, j = map(int, re.search(r"segments (\d+) and (\d+)", str(info.value)).groups())
    # the two named segments are the ones through the crossing at the origin
    for k in (i, j):
        mid = 0.5 * (c[k] + c[(k + 1) % len(c)])
        assert np.hypot(*mid) < 0.02


@pytest.mark.parametrize("n", [200, 3000])
def test_track_going_round_twice_refused(n, tmp_path):
    once = circles(n)
    twice = {k: np.tile(v, 2) for k, v in once.items()}  # the same points, retraced
    with pytest.raises(TrackError, match=r"goes round more than once \(its direction turns 2 times"):
        Track.from_orca_json(write(tmp_path, twice))
    # drawn twice from the angle (points of the two rounds differ by round-off)
    with pytest.raises(TrackError, match="self-intersects|goes round more than once"):
        Track.from_orca_json(write(tmp_path, circles(2 * n, turns=2)))


def test_centre_line_doubling_back_refused():
    d = circles(100)
    for k in ("X", "Y"):
        d[k] = d[k].copy()
    d["X"][10], d["Y"][10] = d["X"][8], d["Y"][8]  # 8 -> 9 -> back to 8's position
    with pytest.raises(TrackError, match="doubles back on itself at point 9"):
        Track(**d)


def test_nan_coordinates_refused(tmp_path):
    d = {k: np.asarray(v, float).tolist() for k, v in circles(1000).items()}
    d["X_o"][500] = float("nan")
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(d))  # the NaN literal
    with pytest.raises(TrackError, match=r"'X_o' contains NaN/inf \(first at index 500\)"):
        Track.from_orca_json(p)


def test_oversized_file_refused_unread(tmp_path):
    p = tmp_path / "huge.json"
    with open(p, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: nothing written
    with pytest.raises(TrackError, match=f"larger than {MAX_FILE_BYTES // 2 ** 20} MB"):
        Track.from_orca_json(p)


@pytest.mark.skipif(not Path("/dev/zero").exists(), reason="no /dev/zero")
def test_endless_device_refused():
    """/dev/zero is a character device, not a file: refused unread (a FIFO the same: tests/test_hostile.py)."""
    with pytest.raises(TrackError, match="/dev/zero: it is a character device, not a regular file"):
        Track.from_orca_json("/dev/zero")


def test_file_of_digits_refused_with_the_reason(tmp_path):
    p = tmp_path / "digits.json"
    p.write_text("1" * 1_000_000)
    with pytest.raises(TrackError, match=r"is not a JSON object .*starts with '1111"):
        Track.from_orca_json(p)
    # a number too long for Python's int conversion inside a track
    d = {k: np.asarray(v, float).tolist() for k, v in circles(100).items()}
    text = json.dumps(d).replace('"X": [', '"X": [' + "7" * 5000 + ", ", 1)
    with pytest.raises(TrackError, match="unreadable number"):
        Track.from_orca_json(write(tmp_path, text, "long_number.json"))


def test_other_non_track_files_refused(tmp_path):
    cases = {"empty.json": ("", "it is empty"), "list.json": ("[1, 2, 3]", "starts with '\\[1, 2, 3\\]'"),
             "deep.json": ('{"X": ' + "[" * 100_000 + "]" * 100_000 + "}", "nested too deeply|not valid JSON")}
    for name, (text, message) in cases.items():
        with pytest.raises(TrackError, match=message):
            Track.from_orca_json(write(tmp_path, text, name))
    p = tmp_path / "latin1.json"
    p.write_bytes(b'{"X": "\xe9"}')
    with pytest.raises(TrackError, match="not UTF-8"):
        Track.from_orca_json(p)


def test_too_many_points_refused_before_conversion():
    big = np.zeros(MAX_POINTS + 1)
    with pytest.raises(TrackError, match=f"too many points: {MAX_POINTS + 1} in 'X' > {MAX_POINTS}"):
        Track.from_dict({k: big for k in T.ORCA_KEYS})


def test_too_long_centre_line_refused():
    Rbig = 3500.0  # extent 9.9 km (allowed), length 22 km
    assert 2 * math.pi * Rbig > MAX_LENGTH_M and 2 * math.sqrt(2) * Rbig < T.MAX_EXTENT_M
    with pytest.raises(TrackError, match=f"more than {MAX_LENGTH_M:g} m"):
        Track(**circles(2000, R=Rbig, w=5.0))


# ------------------------------------------------------------------ fast checks against brute force
def _crossing_pairs_brute(P, Q, same):
    """Every pair tested (main's O(n^2) code): the first crossing (smallest i, then j)."""
    A0, A1, B0, B1 = P, np.roll(P, -1, axis=0), Q, np.roll(Q, -1, axis=0)
    a0, a1 = A0[:, None, :], A1[:, None, :]
    dA, dB = a1 - a0, (B1 - B0)[None]
    o1 = polyline.cross(dA, B0[None] - a0)
    o2 = polyline.cross(dA, B1[None] - a0)
    o3 = polyline.cross(dB, a0 - B0[None])
    o4 = polyline.cross(dB, a1 - B0[None])
    hit = (o1 * o2 < 0) & (o3 * o4 < 0)
    if same:
        hit &= np.arange(len(Q))[None, :] > np.arange(len(P))[:, None]
    idx = np.argwhere(hit)
    return (int(idx[0, 0]), int(idx[0, 1])) if len(idx) else None


def _ray_hits_brute(origins, dirs, poly):
    """Every segment tested: smallest |t| (first segment on ties), nan if none."""
    a, b = poly, np.roll(poly, -1, axis=0)
    t, ok = polyline.line_segment_hits(origins[:, None], dirs[:, None], a[None], b[None])
    t = np.where(ok, t, np.inf)
    best = t[np.arange(len(t)), np.argmin(np.abs(t), axis=1)]
    return np.where(np.isfinite(best), best, np.nan)


def _random_loop(rng, n):
    th = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = (1 + 0.3 * np.sin(rng.integers(1, 6) * th + rng.uniform(0, 6))
         + rng.normal(0, rng.choice([0.0, 0.01, 0.05, 0.2]), n))
    return np.column_stack([r * np.cos(th), r * np.sin(th)]) * rng.uniform(0.2, 20) + rng.uniform(-50, 50, 2)


def test_fast_checks_equal_brute_force():
    """Random loops, smooth to self-crossing, and boundary pairs: the same first crossing and
    the same ray distances, bit for bit, as testing every pair."""
    rng = np.random.default_rng(1)
    crossings = 0
    for trial in range(40):
        n = int(rng.integers(10, 250))
        P = _random_loop(rng, n)
        Q = P[rng.permutation(n)] if trial % 7 == 0 else P * rng.uniform(0.8, 1.2)
        for same, B in ((True, P), (False, Q)):
            expected = _crossing_pairs_brute(P, B, same)
            crossings += expected is not None
            assert polyline.crossing_pairs(P, np.roll(P, -1, axis=0), B, np.roll(B, -1, axis=0), same) == expected
        d = rng.normal(size=(n, 2))
        np.testing.assert_array_equal(polyline.ray_hits(P, d, Q), _ray_hits_brute(P, d, Q))
    assert 5 < crossings < 75  # both outcomes exercised


def test_ray_through_a_vertex_is_not_missed():
    """The cause of main's refusal at 1000 points: a normal through a boundary vertex."""
    tr_pts = circles(1000)
    C = np.column_stack([tr_pts["X"], tr_pts["Y"]])
    O = np.column_stack([tr_pts["X_o"], tr_pts["Y_o"]])
    out = C / R  # radial, through the outer boundary's vertices
    np.testing.assert_allclose(polyline.ray_hits(C, out, O), W, atol=1e-12)
    np.testing.assert_array_equal(polyline.ray_hits(C, out, O), _ray_hits_brute(C, out, O))


@pytest.mark.parametrize("which", ["orca", "paper"])
def test_shipped_track_widths_equal_brute_force(which):
    """The shipped tracks' half widths, recomputed by testing every boundary segment: the same
    floats (the loader's fast search changes no bit of them)."""
    tr = Track.paper() if which == "paper" else Track.from_orca_json(
        Path(__file__).parent / "data" / "orca_track.json")
    C, n = tr.centre, tr.normal(tr.knots)
    t_in, t_out = _ray_hits_brute(C, n, tr.inner), _ray_hits_brute(C, n, tr.outer)
    left, right = (t_in, -t_out) if tr.left_boundary == "inner" else (t_out, -t_in)
    np.testing.assert_array_equal(tr._w_left, left)
    np.testing.assert_array_equal(tr._w_right, right)
    for P in (C, tr.inner, tr.outer):
        assert _crossing_pairs_brute(P, P, True) is None


def test_bunched_points_refused_before_the_pairs_are_formed():
    """A boundary whose points are bunched (here 150 000 of them in a 0.1 mm patch) would give
    ~10^10 segment pairs within the mean spacing: refused by name instead of filling memory."""
    rng = np.random.default_rng(3)
    n = 150_000
    d = circles(n)
    blob = rng.uniform(-5e-5, 5e-5, (n - 2000, 2)) + [R - W, 0.0]
    ring_pts = np.column_stack([d["X_i"], d["Y_i"]])[:: n // 2000][:2000]
    inner = np.vstack([ring_pts[:1000], blob, ring_pts[1000:]])
    d["X_i"], d["Y_i"] = inner[:, 0], inner[:, 1]
    with pytest.raises(TrackError, match="inner boundary: points too unevenly spaced to check"):
        Track(**d)


def test_ray_hits_lines_along_many_segments_equal_brute_force():
    """Lines that run along a polyline pass near all its segments (the worst case of the
    capsule descent): processed a few lines at a time, the same values as brute force."""
    x = np.linspace(0.0, 10.0, 500)
    poly = np.vstack([np.column_stack([x, 1e-3 * np.sin(7 * x)]),
                      np.column_stack([x[::-1], 0.1 + 1e-3 * np.cos(5 * x)])])
    rng = np.random.default_rng(4)
    origins = np.column_stack([rng.uniform(0, 10, 1500), rng.uniform(-0.01, 0.11, 1500)])
    dirs = np.column_stack([np.ones(1500), rng.normal(0, 1e-4, 1500)])
    expected = _ray_hits_brute(origins, dirs, poly)
    assert np.isfinite(expected).sum() > 500  # most lines meet the polyline
    for chunk in (20_000, 50):  # 50 lines x 1000 segments exceed the budget: halved
        np.testing.assert_array_equal(polyline.ray_hits(origins, dirs, poly, chunk=chunk), expected)

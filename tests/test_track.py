"""Track geometry (metampc_drake.models.track)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from metampc_drake.data import data_path
from metampc_drake.models.track import Track, TrackError, build_paper_track

DATA = Path(__file__).parent / "data"


def ring(n=200, R=1.0, w_in=0.2, w_out=0.25, cw=False, repeat_first=False):
    """ORCA dict of a circular track of radius R (analytic truth)."""
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=repeat_first)
    if cw:
        th = -th
    c, s = np.cos(th), np.sin(th)
    return {"X": R * c, "Y": R * s, "X_i": (R - w_in) * c, "Y_i": (R - w_in) * s,
            "X_o": (R + w_out) * c, "Y_o": (R + w_out) * s}


def tolists(d):
    return {k: np.asarray(v, float).tolist() for k, v in d.items()}


def circ_diff(a, b, L):
    return (np.asarray(a) - np.asarray(b) + L / 2) % L - L / 2


@pytest.fixture(scope="module")
def orca():
    return Track.from_orca_json(DATA / "orca_track.json")


@pytest.fixture(scope="module")
def paper():
    return Track.paper()


# ------------------------------------------------------------------ analytic circle
@pytest.mark.parametrize("cw", [False, True], ids=["ccw", "cw"])
def test_circle_geometry(cw):
    R = 1.0
    tr = Track(**ring(R=R, cw=cw))
    assert tr.is_ccw is (not cw)
    assert tr.length == pytest.approx(2 * np.pi * R, rel=1e-7)
    s = np.linspace(0, tr.length, 37)
    sign = -1.0 if cw else 1.0
    np.testing.assert_allclose(tr.curvature(s), sign / R, rtol=3e-4)  # cubic, h = 3 cm
    th = sign * s / R  # polar angle of c(s)
    np.testing.assert_allclose(tr.position(s), np.column_stack([np.cos(th), np.sin(th)]),
                               atol=1e-7)
    expected_heading = np.angle(np.exp(1j * (th + sign * np.pi / 2)))
    np.testing.assert_allclose(np.cos(tr.heading(s) - expected_heading), 1.0, atol=1e-12)
    # left boundary: inner on a ccw track, outer on a cw one
    wl, wr = tr.half_widths(s)
    np.testing.assert_allclose(wl, 0.25 if cw else 0.2, rtol=1e-5)
    np.testing.assert_allclose(wr, 0.2 if cw else 0.25, rtol=1e-5)
    assert tr.left_boundary == ("outer" if cw else "inner")


def test_repeated_first_point_is_accepted():
    a = Track(**ring(n=200))
    b = Track(**ring(n=201, repeat_first=True))
    assert b.n_points == 200
    assert b.length == pytest.approx(a.length, rel=1e-12)


def test_wrap_and_vectorization(orca):
    L = orca.length
    s = np.array([0.3, 2.0, 5.0])
    np.testing.assert_allclose(orca.position(s + L), orca.position(s), atol=1e-12)
    np.testing.assert_allclose(orca.position(s - 3 * L), orca.position(s), atol=1e-11)
    assert orca.position(np.zeros((2, 3))).shape == (2, 3, 2)
    assert orca.curvature(np.zeros((2, 3))).shape == (2, 3)
    assert np.all((orca.wrap([-1e-12, L, 2.5 * L]) >= 0) & (orca.wrap([-1e-12, L, 2.5 * L]) < L))


# ------------------------------------------------------------------ projection
@pytest.mark.parametrize("which", ["orca", "paper"])
def test_project_centre_points_across_wrap(which, orca, paper):
    tr = orca if which == "orca" else paper
    L = tr.length
    rng = np.random.default_rng(10)
    s = np.concatenate([[0.0, 1e-9, 1e-4, 1e-2, L - 1e-2, L - 1e-4, L - 1e-9],
                        rng.uniform(0, L, 50)])
    P = tr.position(s)
    for guess in (None, s + 0.05, s - 0.05):
        ps, ec, el = tr.project(P[:, 0], P[:, 1], s_guess=guess)
        assert np.all((ps >= 0) & (ps < L))
        np.testing.assert_allclose(circ_diff(ps, s, L), 0.0, atol=1e-9)
        np.testing.assert_allclose(ec, 0.0, atol=1e-10)
        np.testing.assert_allclose(el, 0.0, atol=1e-10)
    # a guess on the other side of the start/finish line
    ps, _, _ = tr.project(*tr.position(0.003), s_guess=L - 0.01)
    assert float(ps) == pytest.approx(0.003, abs=1e-9)
    ps, _, _ = tr.project(*tr.position(L - 0.003), s_guess=0.01)
    assert float(ps) == pytest.approx(L - 0.003, abs=1e-9)


@pytest.mark.parametrize("which", ["orca", "paper"])
def test_project_offset_points_sign(which, orca, paper):
    tr = orca if which == "orca" else paper
    L = tr.length
    rng = np.random.default_rng(11)
    s = np.concatenate([[0.0, L - 1e-3], rng.uniform(0, L, 40)])
    n = tr.normal(s)
    for d in (0.1, -0.1):
        P = tr.position(s) + d * n
        ps, ec, el = tr.project(P[:, 0], P[:, 1])
        np.testing.assert_allclose(ec, d, atol=1e-9)  # positive = left of the centre line
        np.testing.assert_allclose(circ_diff(ps, s, L), 0.0, atol=1e-8)
    # left is inward on a counter-clockwise track: towards the inner boundary
    P = tr.position(s[:5]) + 0.1 * n[:5]
    d_in = np.min(np.hypot(*(tr.inner[None] - P[:, None]).transpose(2, 0, 1)), axis=1)
    d_out = np.min(np.hypot(*(tr.outer[None] - P[:, None]).transpose(2, 0, 1)), axis=1)
    assert np.all(d_in < d_out)


def test_lag_error_sign(orca):
    s = 3.0
    X, Y = orca.position(s)
    e_c, e_l = orca.errors(X, Y, s + 0.01)  # reference ahead of the point: lagging
    assert float(e_l) == pytest.approx(0.01, rel=1e-3)
    assert abs(float(e_c)) < 1e-3  # ~ curvature * 0.01² / 2
    e_c, e_l = orca.errors(X, Y, s - 0.01)
    assert float(e_l) == pytest.approx(-0.01, rel=1e-3)


def test_project_against_brute_force(orca):
    rng = np.random.default_rng(12)
    s_true = rng.uniform(0, orca.length, 200)
    P = orca.position(s_true) + rng.normal(0, 0.08, (200, 2))
    dense = orca.position(np.linspace(0, orca.length, 200_000, endpoint=False))
    dmin = np.array([np.min(np.hypot(*(dense - p).T)) for p in P])
    _, ec, el = orca.project(P[:, 0], P[:, 1])
    np.testing.assert_allclose(np.abs(ec), dmin, atol=1e-6)
    assert np.max(np.abs(el)) < 1e-10


@pytest.mark.parametrize("path", ["vector", "scalar"])
def test_local_projection_converges_in_a_few_newton_steps(paper, path):
    """The plant's local projection (s_guess, window): the returned s solves the first-order
    condition t(s)·(p − c(s)) = 0 to round-off and Newton's quadratic convergence ends the
    refinement after a handful of evaluations (a converged iterate is not bisected away).
    ``vector``: one-point arrays (``_refine``, counting ``_g``); ``scalar``: float inputs
    (``_project_point``, counting spline evaluations ``_piece``, 3 of them outside Newton)."""
    rng = np.random.default_rng(5)
    s_true = rng.uniform(0, paper.length, 300)
    P = paper.position(s_true) + paper.normal(s_true) * rng.uniform(-0.2, 0.2, (300, 1))
    name, extra = ("_g", 0) if path == "vector" else ("_piece", 3)
    calls = []
    f = getattr(paper, name)
    setattr(paper, name, lambda *a: (calls.append(1), f(*a))[1])
    try:
        counts = []
        for p, s in zip(P, s_true):
            calls.clear()
            if path == "vector":
                s_hat, _, e_l = paper.project(p[:1], p[1:], s_guess=s + 0.02, window=0.5)
            else:  # the Python float path itself (project takes its compiled twin where numba is)
                s_hat, _, e_l = paper._project_point(float(p[0]), float(p[1]), s + 0.02, 0.5)
            counts.append(len(calls) - extra)
            assert abs(np.ravel(e_l)[0]) < 1e-12
            assert abs(_wrap(np.ravel(s_hat)[0] - s, paper.length)) < 1e-9
    finally:
        delattr(paper, name)
    assert min(counts) >= 3  # the path under test did the work
    assert max(counts) <= 8, max(counts)  # 2 bracket ends + Newton (was up to 41 with bisection)


@pytest.mark.parametrize("which", ["orca", "paper"])
def test_scalar_projection_equals_the_vectorized_one(which, orca, paper):
    """Float inputs take the scalar path (Python floats on the spline pieces), arrays the
    vectorized one (scipy): bit for bit the same s and errors (so closed loops do not change),
    with and without a guess, across the start/finish line and off the centre line."""
    tr = orca if which == "orca" else paper
    L = tr.length
    rng = np.random.default_rng(13)
    s = np.concatenate([[0.0, 1e-9, L - 1e-9, L - 1e-3, 2e-3], rng.uniform(0, L, 300)])
    off = rng.uniform(-0.2, 0.2, s.size)
    P = tr.position(s) + off[:, None] * tr.normal(s)
    guesses = s + rng.uniform(-0.05, 0.05, s.size)
    for i in range(s.size):
        for guess in (None, float(guesses[i])):
            a = tr.project(float(P[i, 0]), float(P[i, 1]), s_guess=guess, window=0.5)
            b = tr.project(P[i:i + 1, 0], P[i:i + 1, 1], s_guess=guess, window=0.5)
            assert 0.0 <= float(a[0]) < L
            assert (float(a[0]), float(a[1]), float(a[2])) == (b[0][0], b[1][0], b[2][0])
    # the spline and its derivatives at a float, against scipy's
    for v in (0.0, 1e-9, float(s[7]), L - 1e-9):
        assert tr._piece(v) == tuple(float(w) for f in (tr._cs, tr._d1, tr._d2) for w in f(v))
    # far off (a diverged rollout: squares overflow Python floats) or not a number: as numpy
    with np.errstate(all="ignore"):
        for X, Y in ((1e200, 1.0), (0.5, -1e160), (np.nan, 0.0)):
            a = tr.project(X, Y, s_guess=1.0)
            b = tr.project(np.array([X]), np.array([Y]), s_guess=1.0)
            np.testing.assert_array_equal(np.array(a, dtype=float), np.ravel(b))


def _wrap(d, length):
    return (d + 0.5 * length) % length - 0.5 * length


# ------------------------------------------------------------------ shipped tracks
def test_orca_track(orca):
    assert orca.n_points == 489
    assert orca.is_ccw
    assert orca.length == pytest.approx(17.8, abs=0.1)
    assert np.median(orca.widths) == pytest.approx(0.37, abs=0.003)
    # index-aligned boundary points are 0.37 m apart in the file
    np.testing.assert_allclose(np.hypot(*(orca.inner - orca.outer).T), 0.37, atol=1e-3)
    assert orca.left_boundary == "inner"


def test_paper_track(paper):
    assert paper.is_ccw
    assert 11.0 < paper.length < 12.0  # ≈ 11.54 m
    np.testing.assert_allclose(paper.widths, 0.46, atol=0.003)
    wl, wr = paper.half_widths(np.linspace(0, paper.length, 1000))
    np.testing.assert_allclose(wl, 0.23, atol=0.004)
    np.testing.assert_allclose(wr, 0.23, atol=0.004)
    assert paper.min_radius > 0.25
    np.testing.assert_allclose(paper.position(0.0), [0.15, -1.05], atol=1e-3)  # start line
    assert abs(float(paper.heading(0.0))) < 1e-3  # first straight goes along +x


def test_paper_ground_truth_lap_stays_on_track(paper):
    """The paper's ground-truth MPCC lap (from its figure) lies inside the built track."""
    rt = json.loads(data_path("paper_figures.json").read_text())["race_track"]
    lap = np.asarray(rt["ground_truth_lap"])
    s, ec, _ = paper.project(lap[:, 0], lap[:, 1])
    wl, wr = paper.half_widths(s)
    assert np.all(ec < wl) and np.all(-ec < wr)
    assert s[-1] > 0.95 * paper.length  # the lap goes all the way round


def test_paper_track_json_is_reproducible(paper):
    built = build_paper_track()
    for a, b in ((built.centre, paper.centre), (built.inner, paper.inner),
                 (built.outer, paper.outer)):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_orca_json_round_trip(orca, tmp_path):
    p = orca.to_orca_json(tmp_path / "t.json")
    d = json.loads(p.read_text())
    assert set(d) == {"X", "Y", "X_i", "Y_i", "X_o", "Y_o"}
    assert len(d["X"]) == orca.n_points  # first point not repeated
    again = Track.from_orca_json(p)
    assert again.length == pytest.approx(orca.length, rel=1e-12)
    np.testing.assert_array_equal(again.widths, orca.widths)


# ------------------------------------------------------------------ malformed tracks
def _bad_cases():
    good = ring(n=100)
    cases = {}
    cases["not_json"] = ("{\"X\": [1, 2,", "not valid JSON")
    cases["not_object"] = ("[1, 2, 3]", "JSON object")
    d = tolists(good)
    del d["Y_o"]
    cases["missing_key"] = (d, "missing key")
    d = tolists(good)
    d["X_i"] = d["X_i"][:-1]
    cases["different_lengths"] = (d, "different lengths")
    cases["too_few_points"] = (tolists(ring(n=8)), "too few points")
    d = tolists(good)
    d["Y"][17] = float("nan")
    cases["nan"] = (d, "NaN/inf")
    d = tolists(good)
    d["X_o"][3] = float("inf")
    cases["inf"] = (d, "NaN/inf")
    d = tolists(good)
    d["X"][5] = "a"
    cases["non_numeric"] = (d, "holds a string \\('a'\\) at index 5: coordinates are numbers")
    th = np.linspace(0, 1.6 * np.pi, 100)
    arc = {"X": np.cos(th), "Y": np.sin(th), "X_i": 0.8 * np.cos(th), "Y_i": 0.8 * np.sin(th),
           "X_o": 1.2 * np.cos(th), "Y_o": 1.2 * np.sin(th)}
    cases["not_closed"] = (tolists(arc), "not closed")
    t = np.linspace(0, 2 * np.pi, 120, endpoint=False)  # figure eight
    c = np.column_stack([np.sin(t), np.sin(t) * np.cos(t)])
    eight = {"X": c[:, 0], "Y": c[:, 1], "X_i": 1.1 * c[:, 0], "Y_i": 1.1 * c[:, 1],
             "X_o": 0.9 * c[:, 0], "Y_o": 0.9 * c[:, 1]}
    cases["centre_self_intersects"] = (tolists(eight), "centre line self-intersects")
    d = tolists(good)
    d["X_i"][10], d["X_i"][11] = d["X_i"][11], d["X_i"][10]
    d["Y_i"][10], d["Y_i"][11] = d["Y_i"][11], d["Y_i"][10]
    cases["boundary_self_intersects"] = (d, "inner boundary self-intersects")
    d = tolists(good)
    th = np.linspace(0, 2 * np.pi, 100, endpoint=False)
    r_in = 1.0 + 0.1 * np.sin(3 * th)  # weaves across the centre line (r = 1)
    d["X_i"], d["Y_i"] = (r_in * np.cos(th)).tolist(), (r_in * np.sin(th)).tolist()
    cases["boundary_crosses_centre"] = (d, "crosses the centre line")
    same = ring(n=100)
    same["X_i"], same["Y_i"] = 1.1 * same["X"], 1.1 * same["Y"]
    same["X_o"], same["Y_o"] = 1.3 * same["X"], 1.3 * same["Y"]
    cases["same_side"] = (tolists(same), "non-positive width")
    zero = ring(n=100)
    zero["X_i"], zero["Y_i"] = zero["X"], zero["Y"]
    cases["zero_width"] = (tolists(zero), "inner boundary lies on the centre line")
    d = tolists(good)
    d["X"][21], d["Y"][21] = d["X"][20], d["Y"][20]
    cases["repeated_point"] = (d, "repeated consecutive points")
    return cases


BAD = _bad_cases()


@pytest.mark.parametrize("case", sorted(BAD))
def test_malformed_track_refused(case, tmp_path):
    content, message = BAD[case]
    p = tmp_path / f"{case}.json"
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(TrackError, match=message) as info:
        Track.from_orca_json(p)
    assert isinstance(info.value, ValueError)
    assert str(p) in str(info.value)


def test_unreadable_file_refused(tmp_path):
    with pytest.raises(TrackError, match="cannot read"):
        Track.from_orca_json(tmp_path / "missing.json")
    d = tmp_path / "a_directory.json"
    d.mkdir()
    with pytest.raises(TrackError, match="cannot read"):
        Track.from_orca_json(d)


def test_good_ring_file_loads(tmp_path):
    p = tmp_path / "ring.json"
    p.write_text(json.dumps(tolists(ring(n=100))))
    tr = Track.from_orca_json(p)
    assert tr.length == pytest.approx(2 * math.pi, rel=1e-5)


def test_track_refuses_absurd_extent_and_double_loops(tmp_path):
    """Extreme coordinates (wrong units) and a centre line drawn twice are refused by name."""
    import json as _json
    from metampc_drake.models.track import Track, TrackError
    base = _json.loads((__import__("pathlib").Path(__file__).parent / "data" / "orca_track.json").read_text())
    huge = {k: [v * 1e300 for v in vals] for k, vals in base.items()}
    with pytest.raises(TrackError, match="extent"):
        Track.from_dict(huge)
    twice = {k: vals + vals for k, vals in base.items()}
    with pytest.raises(TrackError, match="more than once"):
        Track.from_dict(twice)

"""Online tire-force learning: the force observer, the per-output BlrEstimator, TireForceEstimator.

Ground truth is independent of the code under test where it matters: the plant is
``models.race_car.rk4_step`` driven by known tires (Pacejka curves or a feature model with known
weights), features and the lateral-force inversion of the single-update check are re-derived by
hand, and the posterior is ``blr.batch_posterior`` (a different algorithm from the estimator's
information-form recursion).
"""

import numpy as np

from metampc_drake import compiled
import pytest

from metampc_drake.learning import blr
from metampc_drake.learning.featuremap import FeatureModel, SoRFeatures
from metampc_drake.models import race_car as rc
from metampc_drake.models.race_car import PAPER_PARAMS as P
from metampc_drake.models.tires import base_tire_pair
from metampc_drake.systems.blr_estimator import STATS, BlrEstimator
from metampc_drake.systems.tire_estimator import TireForceEstimator, tire_observation
from float_paths import assert_same_floats

DT = 1.0 / 120.0
E = 6
Z = np.linspace(-0.45, 0.45, E)[:, None]
ELL, S2 = 0.15, 1.0
NOISE_VAR = 1e-4  # (0.01 N)²
PRIOR_VAR = 1.0


def sor_by_hand(s):
    return S2 * np.exp(-((s - Z[:, 0]) ** 2) / (2 * ELL**2))


def fitted_alphas():
    """True weights: least-squares fits of the base Pacejka pair on a slip grid (any α would do)."""
    s = np.linspace(-0.5, 0.5, 201)
    Phi = np.stack([sor_by_hand(v) for v in s])
    pair = base_tire_pair()
    return [np.linalg.lstsq(Phi, tire(s), rcond=None)[0] for tire in (pair.front, pair.rear)]


ALPHA_F, ALPHA_R = fitted_alphas()


def make_model():
    return FeatureModel(SoRFeatures(Z, ELL, S2), np.zeros((2, E)),
                        np.stack([PRIOR_VAR * np.eye(E)] * 2), [NOISE_VAR, NOISE_VAR])


def feature_tires():
    """The plant's tires ARE the feature model with the true weights: F = Φ(s)ᵀα exactly."""
    return (lambda s: float(sor_by_hand(float(s)) @ ALPHA_F),
            lambda s: float(sor_by_hand(float(s)) @ ALPHA_R))


def trajectory(tires, n, seed=0, dt=DT, x0=(0.0, 0.0, 0.0, 1.5, 0.0, 0.0)):
    """Noise-free rollout with random inputs (held 12 steps): states (n+1, 6), inputs (n, 2)."""
    rng = np.random.default_rng(seed)
    X, U = [np.array(x0, float)], []
    for k in range(n):
        if k % 12 == 0:
            u = np.array([rng.uniform(0.1, 0.4), rng.uniform(-0.35, 0.35)])
        X.append(rc.rk4_step(X[-1], u, dt, tires, P))
        U.append(u)
    return np.array(X), np.array(U)


def ports(system, kind):
    n = system.num_input_ports() if kind == "in" else system.num_output_ports()
    get = system.get_input_port if kind == "in" else system.get_output_port
    return {get(i).get_name(): get(i).size() for i in range(n)}


def start(est, x0):
    ctx = est.CreateDefaultContext()
    est.GetInputPort("state").FixValue(ctx, np.asarray(x0, float))
    est.GetInputPort("control").FixValue(ctx, np.zeros(est.GetInputPort("control").size()))
    est.ExecuteInitializationEvents(ctx)
    return ctx


def step(est, ctx, x, u):
    est.GetInputPort("state").FixValue(ctx, np.asarray(x, float))
    est.GetInputPort("control").FixValue(ctx, np.asarray(u, float))
    ctx.SetDiscreteState(est.EvalUniquePeriodicDiscreteUpdate(ctx))


def stats(est, ctx):
    return dict(zip(STATS, est.GetOutputPort("estimator_stats").Eval(ctx)))


def outputs(est, ctx):
    return (est.GetOutputPort("alpha_mean").Eval(ctx).copy(),
            est.GetOutputPort("alpha_cov").Eval(ctx).copy())


# ----------------------------------------------------------------------------- observer

def test_observer_inverts_lateral_dynamics_to_second_order():
    """Noise-free Pacejka steps: observed forces = tire curves at the midpoint slips + O(dt²)."""
    pair = base_tire_pair()
    X, U = trajectory(pair, 240, seed=1)
    errors = {}
    for dt in (DT, DT / 2):
        obs = tire_observation(P, dt)
        err = []
        for k in range(0, 240, 4):
            x1 = rc.rk4_step(X[k], U[k], dt, pair, P)
            z, y = obs(X[k], U[k], x1)
            assert z.shape == (2, 1) and y.shape == (2,)
            # the slips are those of the midpoint state, under the documented convention
            xm = 0.5 * (X[k] + x1)
            s_f = U[k][1] - np.arctan2(xm[4] + xm[5] * P.lf, xm[3])
            s_r = -np.arctan2(xm[4] - xm[5] * P.lr, xm[3])
            np.testing.assert_allclose(z[:, 0], [s_f, s_r], rtol=0, atol=1e-15)
            err.append(y - [pair.front(s_f), pair.rear(s_r)])
        errors[dt] = np.abs(np.array(err)).max(0)
    # small against the peak forces (~0.2 N) at 120 Hz and shrinking ~4x per halving of dt
    assert np.all(errors[DT] < 5e-3)
    ratio = errors[DT] / errors[DT / 2]
    assert np.all((ratio > 3.0) & (ratio < 5.5)), ratio
    # the data are informative: the trajectory covers a useful slip range on both axles
    S = np.array([tire_observation(P)(X[k], U[k], X[k + 1])[0][:, 0] for k in range(240)])
    assert S[:, 0].min() < -0.2 and S[:, 0].max() > 0.2 and np.ptp(S[:, 1]) > 0.3


def test_observer_rejections():
    obs = tire_observation(P, DT, vx_min=0.3)
    pair = base_tire_pair()
    x0 = np.array([0.0, 0.0, 0.1, 1.5, 0.05, 0.5])
    u = np.array([0.3, 0.1])
    x1 = rc.rk4_step(x0, u, DT, pair, P)
    assert obs(x0, u, x1) is not None
    slow = x0.copy(); slow[3] = 0.2
    assert obs(slow, u, rc.rk4_step(slow, u, DT, pair, P)) is None          # v_x < vx_min
    assert obs(x0, u, np.r_[x1[:4], np.nan, x1[5]]) is None                 # non-finite state
    assert obs(x0, [0.3, np.inf], x1) is None                               # non-finite input
    skid = x0.copy(); skid[4] = 1.2                                         # |s| ≈ 0.7 rad > 0.6
    assert obs(skid, u, rc.rk4_step(skid, u, DT, pair, P)) is None
    assert tire_observation(P, DT, max_slip=1.0)(skid, u, rc.rk4_step(skid, u, DT, pair, P)) is not None


# ----------------------------------------------------------------------------- estimator

def test_ports_and_one_update_by_hand():
    model = make_model()
    est = TireForceEstimator(model, P)
    assert isinstance(est, BlrEstimator)
    assert ports(est, "in") == {"state": 6, "control": 2}
    assert ports(est, "out") == {"alpha_mean": 2 * E, "alpha_cov": 2 * E * E, "estimator_stats": len(STATS)}
    attr = est.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attr.period_sec() == pytest.approx(DT) and attr.offset_sec() == pytest.approx(DT / 3)
    x0 = np.array([0.3, -0.2, 0.4, 1.8, 0.04, 0.9])
    u = np.array([0.25, 0.15])
    x1 = rc.rk4_step(x0, u, DT, feature_tires(), P)
    ctx = start(est, x0)
    mean0, cov0 = outputs(est, ctx)
    np.testing.assert_allclose(mean0, 0.0, atol=1e-15)
    np.testing.assert_allclose(cov0.reshape(2, E, E), [np.eye(E)] * 2, atol=1e-14)
    step(est, ctx, x1, u)
    assert stats(est, ctx) == {"updates": 1, "rejected": 0, "resets": 0}
    # the measurement by hand: 2×2 solve of the lateral dynamics at the midpoint
    xm, d = 0.5 * (x0 + x1), u[1]
    A = np.array([[np.cos(d), 1.0], [P.lf * np.cos(d), -P.lr]])
    rhs = [P.m * ((x1[4] - x0[4]) / DT + xm[3] * xm[5]), P.Iz * (x1[5] - x0[5]) / DT]
    F = np.linalg.solve(A, rhs)
    slips = [d - np.arctan2(xm[4] + xm[5] * P.lf, xm[3]), -np.arctan2(xm[4] - xm[5] * P.lr, xm[3])]
    mean, cov = outputs(est, ctx)
    for k in range(2):
        m_ref, S_ref = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR,
                                           sor_by_hand(slips[k])[None, :], [F[k]])
        np.testing.assert_allclose(mean[k * E:(k + 1) * E], m_ref, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(cov[k * E * E:(k + 1) * E * E], S_ref.ravel(), rtol=1e-8, atol=1e-10)
    # front and rear were updated with their own slips: the two posteriors differ
    assert np.max(np.abs(mean[:E] - mean[E:])) > 1e-2


def test_estimator_recovers_true_weights_and_matches_batch():
    tires = feature_tires()
    N = 360
    X, U = trajectory(tires, N, seed=3)
    est = TireForceEstimator(make_model(), P)
    ctx = start(est, X[0])
    obs = tire_observation(P, DT)
    data = []
    for k in range(N):
        step(est, ctx, X[k + 1], U[k])
        data.append(obs(X[k], U[k], X[k + 1]))
    kept = [m for m in data if m is not None]
    s = stats(est, ctx)
    assert s == {"updates": len(kept), "rejected": N - len(kept), "resets": 0} and len(kept) > 300
    mean, cov = outputs(est, ctx)
    for k, alpha in enumerate((ALPHA_F, ALPHA_R)):
        slips = np.array([z[k, 0] for z, _ in kept])
        Y = np.array([y[k] for _, y in kept])
        Phi = np.stack([sor_by_hand(v) for v in slips])
        m_ref, S_ref = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR, Phi, Y)
        mk, Sk = mean[k * E:(k + 1) * E], cov[k * E * E:(k + 1) * E * E].reshape(E, E)
        np.testing.assert_allclose(mk, m_ref, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(Sk, S_ref, rtol=1e-8, atol=1e-10)
        # predictions on the slip range the data cover ≈ the true curve (observer error is O(dt²))
        grid = np.linspace(np.quantile(slips, 0.02), np.quantile(slips, 0.98), 41)
        G = np.stack([sor_by_hand(v) for v in grid])
        truth = G @ alpha
        # (measured: 0.5% front, 0.13% rear of the peak force; the prior predicts 0, i.e. 100%)
        assert np.max(np.abs(G @ mk - truth)) < 0.01 * np.max(np.abs(truth)), k


def test_rejected_measurements_are_counted_and_leave_estimate_bit_identical():
    tires = feature_tires()
    X, U = trajectory(tires, 20, seed=5)
    est = TireForceEstimator(make_model(), P)
    ctx = start(est, X[0])
    for k in range(10):
        step(est, ctx, X[k + 1], U[k])
    assert stats(est, ctx) == {"updates": 10, "rejected": 0, "resets": 0}
    mean1, cov1 = outputs(est, ctx)
    u = U[10]
    # slow: v_x below the 0.3 m/s threshold
    slow = X[10].copy(); slow[3] = 0.25
    step(est, ctx, slow, u)
    assert stats(est, ctx) == {"updates": 10, "rejected": 1, "resets": 0}   # (x_10 → slow) rejected
    step(est, ctx, rc.rk4_step(slow, u, DT, tires, P), u)
    assert stats(est, ctx) == {"updates": 10, "rejected": 2, "resets": 0}
    # NaN state: rejected; the next state has no valid predecessor (not counted)
    step(est, ctx, np.r_[X[11][:5], np.nan], u)
    assert stats(est, ctx)["rejected"] == 3
    step(est, ctx, X[11], u)
    assert stats(est, ctx) == {"updates": 10, "rejected": 3, "resets": 0}
    # huge slip (|s| > 0.6 rad): v_y = 2 v_x
    skid = X[11].copy(); skid[4] = 2 * skid[3]   # huge slip, also at the midpoint of the jump
    step(est, ctx, skid, u)
    step(est, ctx, rc.rk4_step(skid, u, DT, tires, P), u)
    assert stats(est, ctx) == {"updates": 10, "rejected": 5, "resets": 0}
    mean2, cov2 = outputs(est, ctx)
    np.testing.assert_array_equal(mean2, mean1)
    np.testing.assert_array_equal(cov2, cov1)
    # and the estimator still learns afterwards
    step(est, ctx, X[11], u)
    step(est, ctx, X[12], U[11])
    assert stats(est, ctx)["updates"] == 11


def shared_vs_rows_estimators(z_rows):
    model = make_model()

    def obs_shared(x_prev, u, x):
        return np.array([x[0]]), [x[1], x[2]]

    def obs_rows(x_prev, u, x):
        return z_rows(x), [x[1], x[2]]

    return (BlrEstimator(model, obs_shared, 3, 1, 0.1), BlrEstimator(model, obs_rows, 3, 1, 0.1))


def test_shared_and_per_output_feature_inputs_agree_when_rows_are_equal():
    a, b = shared_vs_rows_estimators(lambda x: np.array([[x[0]], [x[0]]]))
    ca, cb = start(a, [0.0, 0.0, 0.0]), start(b, [0.0, 0.0, 0.0])
    for x in ([0.1, 0.2, -0.1], [-0.2, 0.05, 0.3], [0.3, -0.1, 0.0]):
        step(a, ca, x, [0.0]); step(b, cb, x, [0.0])
    for pa, pb in zip(outputs(a, ca), outputs(b, cb)):
        np.testing.assert_array_equal(pa, pb)
    # with different rows, output 1 sees its own inputs
    _, c = shared_vs_rows_estimators(lambda x: np.array([[x[0]], [-x[0]]]))
    cc = start(c, [0.0, 0.0, 0.0])
    step(c, cc, [0.1, 0.2, -0.1], [0.0])
    m_ref, _ = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR, sor_by_hand(-0.1)[None], [-0.1])
    np.testing.assert_allclose(outputs(c, cc)[0][E:], m_ref, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("z", [np.zeros((3, 1)), np.zeros((2, 2)), np.array([[0.1], [np.nan]])])
def test_bad_per_output_feature_inputs_are_rejected(z):
    est = BlrEstimator(make_model(), lambda xp, u, x: (z, [0.1, 0.2]), 1, 1, 0.1)
    ctx = start(est, [0.0])
    before = outputs(est, ctx)
    step(est, ctx, [0.0], [0.0])
    assert stats(est, ctx) == {"updates": 0, "rejected": 1, "resets": 0}
    for p0, p1 in zip(before, outputs(est, ctx)):
        np.testing.assert_array_equal(p0, p1)


def test_sequential_mode_is_the_paper_update_per_output():
    tires = feature_tires()
    X, U = trajectory(tires, 60, seed=8)
    model = make_model()
    eta, sw = 0.05, 0.02
    est = TireForceEstimator(model, P, sequential=(eta, sw))
    ctx = start(est, X[0])
    refs = [blr.SequentialMeanBLR(np.zeros(E), eta=eta, sigma_w=sw) for _ in range(2)]
    obs = tire_observation(P, DT)
    for k in range(60):
        step(est, ctx, X[k + 1], U[k])
        m = obs(X[k], U[k], X[k + 1])
        if m is not None:
            for d in range(2):
                refs[d].update(sor_by_hand(m[0][d, 0]), float(m[1][d]))
    assert stats(est, ctx)["updates"] == refs[0].num_updates > 50
    mean, cov = outputs(est, ctx)
    # (sor_by_hand rounds differently from SoRFeatures: agreement to rounding)
    np.testing.assert_allclose(mean, np.concatenate([r.mean for r in refs]), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(cov, np.concatenate([model.prior_cov[d].ravel() for d in range(2)]))
    assert np.max(np.abs(mean)) > 1e-3
    # the hand-written rule, minus sign on the regularizer (docs/method.md)
    mu, phi, y = np.array([0.2, -0.1]), np.array([0.5, 1.0]), 0.3
    np.testing.assert_allclose(blr.sequential_mean_update(mu, phi, y, eta, sw),
                               mu + eta * ((y - mu @ phi) * phi - sw**2 * mu), rtol=1e-14)
    with pytest.raises(ValueError):
        TireForceEstimator(model, P, forgetting=0.99, sequential=(eta, sw))


def test_forgetting_is_weighted_batch():
    tires = feature_tires()
    X, U = trajectory(tires, 40, seed=9)
    lam = 0.95
    est = TireForceEstimator(make_model(), P, forgetting=lam)
    ctx = start(est, X[0])
    obs = tire_observation(P, DT)
    kept = []
    for k in range(40):
        step(est, ctx, X[k + 1], U[k])
        m = obs(X[k], U[k], X[k + 1])
        if m is not None:
            kept.append(m)
    n = len(kept)
    w = lam ** np.arange(n - 1, -1, -1)   # sample i weighted λ^(n−1−i): scale rows by √w
    mean = outputs(est, ctx)[0]
    for d in range(2):
        Phi = np.stack([sor_by_hand(z[d, 0]) for z, _ in kept]) * np.sqrt(w)[:, None]
        Y = np.array([y[d] for _, y in kept]) * np.sqrt(w)
        m_ref, _ = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR, Phi, Y)
        np.testing.assert_allclose(mean[d * E:(d + 1) * E], m_ref, rtol=1e-7, atol=1e-8)


# ----------------------------------------------------------------------------- in a diagram

def test_in_diagram_with_plant_matches_batch_on_logged_pairs():
    """Plant (120 Hz, no noise) + inputs switching like the 30 Hz controller + estimator.

    The default offset period/3 must pair x_k → x_{k+1} with the input the plant held over the
    step: the estimate equals the batch posterior of the logged (x_k, u_k, x_{k+1}) triples.
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
    from pydrake.systems.primitives import LogVectorOutput

    from metampc_drake.models.track import Track
    from metampc_drake.systems.race_car import RaceCarPlant

    rng = np.random.default_rng(11)
    inputs = np.c_[rng.uniform(0.15, 0.35, 40), rng.uniform(-0.3, 0.3, 40)]

    class Inputs(LeafSystem):  # piecewise-constant input, switching at j/30 + dt·2/3
        def __init__(self):
            super().__init__()
            self._u = self.DeclareDiscreteState(BasicVector(inputs[0]))
            self.DeclareStateOutputPort("u", self._u)
            self.DeclarePeriodicDiscreteUpdateEvent(1 / 30, DT * 2 / 3, self._next)
            self._j = 0

        def _next(self, context, state):
            self._j += 1
            state.get_mutable_vector(self._u).SetFromVector(inputs[self._j % len(inputs)])

    track = Track.paper()
    p = track.position(0.0)
    x0 = [p[0], p[1], float(track.heading(0.0)), 1.5, 0.0, 0.0]
    b = DiagramBuilder()
    plant = b.AddSystem(RaceCarPlant(track, P, x0=x0, noise_std=[0.0, 0.0, 0.0]))
    src = b.AddSystem(Inputs())
    est = b.AddSystem(TireForceEstimator(make_model(), P))
    b.Connect(src.get_output_port(), plant.GetInputPort("u"))
    b.Connect(plant.GetOutputPort("state"), est.GetInputPort("state"))
    b.Connect(src.get_output_port(), est.GetInputPort("control"))
    log_x = LogVectorOutput(plant.GetOutputPort("state"), b, DT)
    log_u = LogVectorOutput(src.get_output_port(), b, DT)
    diagram = b.Build()
    sim = Simulator(diagram)
    sim.Initialize()
    sim.AdvanceTo(1.0 + DT / 4)     # estimator updates at k/120 + 1/360, k = 0..119
    ctx = sim.get_context()
    ectx = est.GetMyContextFromRoot(ctx)
    Xl = log_x.FindLog(ctx).data().T
    Ul = log_u.FindLog(ctx).data().T
    assert len(Xl) == 121                      # x_k sampled at k/120 (before the step), k = 0..120
    s = stats(est, ectx)
    assert s["updates"] + s["rejected"] == 120 and s["updates"] > 100
    obs = tire_observation(P, DT)
    kept = [m for m in (obs(Xl[k], Ul[k], Xl[k + 1]) for k in range(120)) if m is not None]
    assert len(kept) == s["updates"]
    mean = outputs(est, ectx)[0]
    for d in range(2):
        Phi = np.stack([sor_by_hand(z[d, 0]) for z, _ in kept])
        m_ref, _ = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR, Phi, [y[d] for _, y in kept])
        np.testing.assert_allclose(mean[d * E:(d + 1) * E], m_ref, rtol=1e-8, atol=1e-8)
    # and the measurements are the plant's true Pacejka forces (right input paired, O(dt²))
    pair = base_tire_pair(P)
    err = [np.abs(y - [pair.front(z[0, 0]), pair.rear(z[1, 0])]).max() for z, y in kept]
    assert max(err) < 5e-3


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_compiled_update_is_the_numpy_one_bit_for_bit():
    """On the numba backend, SoR features of the slip take ``compiled.blr.multi_info_update``:
    along a driven trajectory (the shipped MMPC basis and this file's), with non-finite and
    overflowing samples mixed in, every estimate equals the numpy path's to the byte (to
    round-off where numpy's exp is not the C library's: ``float_paths``), and the same samples are
    rejected."""
    pytest.importorskip("numba")
    from metampc_drake.data import SHIPPED, data_path
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    X, U = trajectory(base_tire_pair(), 600, seed=3)
    huge = FeatureModel(SoRFeatures(Z, ELL, 1e160), np.zeros((2, E)), np.stack([np.eye(E)] * 2), [1e-4, 1e-4])
    shipped = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
    for model in (make_model(), shipped, huge):
        fast, slow = TireForceEstimator(model), TireForceEstimator(model)
        assert fast._sor is not None
        contexts = [start(est, X[0]) for est in (fast, slow)]
        for k in range(1, len(X)):
            x = X[k].copy()
            if k % 97 == 0:
                x[4] = np.nan
            for est, ctx, backend in zip((fast, slow), contexts, ("numba", "numpy")):
                with compiled.using(backend):
                    step(est, ctx, x, U[k - 1])
            a, b = (ctx.get_discrete_state(0).get_value() for ctx in contexts)
            assert_same_floats(a, b, what=f"step {k}")
        sa, sb = stats(fast, contexts[0]), stats(slow, contexts[1])
        assert sa == sb and sa["rejected"] >= 6
        if model is huge:  # |φ|²/σ² overflows: every sample rejected, the prior kept
            assert sa["updates"] == 0
        else:
            assert sa["updates"] > 500


def test_compiled_means_are_lapacks_to_round_off():
    """On the numba backend the ``alpha_mean`` output takes ``compiled.blr.info_to_mean`` (Cholesky
    and two triangular solves): along a driven trajectory (the shipped MMPC basis) the tire curve of
    every mean is that of LAPACK's (``blr.info_to_mean``) to 1e-7 of its peak.  (The information
    matrices of 14 SoR features are ill-conditioned: two exact solvers' α differ by ~1e-5 of their
    size along the directions the features hardly see, their curves by ~3e-9.)  An information
    matrix that is not positive definite raises the numpy path's error, not a mean."""
    pytest.importorskip("numba")
    from metampc_drake.data import SHIPPED, data_path
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
    est = TireForceEstimator(model)
    X, U = trajectory(base_tire_pair(), 400, seed=5)
    ctx = start(est, X[0])
    port = est.GetOutputPort("alpha_mean")
    E, n = model.num_features, blr.state_size(model.num_features)
    phi = np.array([model.features(np.array([s])) for s in np.linspace(-0.6, 0.6, 121)])  # (121, E)
    worst = 0.0
    for k in range(1, len(X)):
        step(est, ctx, X[k], U[k - 1])
        if k % 20 == 0:
            info = ctx.get_discrete_state(0).get_value()
            want = np.concatenate([blr.info_to_mean(info[d * n:(d + 1) * n], E) for d in range(2)])
            got = port.Eval(ctx)
            for d in range(2):  # the tire curves of the two means
                a, b = phi @ got[d * E:(d + 1) * E], phi @ want[d * E:(d + 1) * E]
                worst = max(worst, float(np.max(np.abs(a - b)) / np.max(np.abs(b))))
    assert 0.0 < worst < 1e-7
    info = ctx.get_discrete_state(0).CopyToVector()
    info[E] = -1.0  # Λ_0[0, 0] < 0: not positive definite
    ctx.SetDiscreteState(0, info)
    with pytest.raises(ValueError, match="not positive definite"):
        port.Eval(ctx)

"""Checkpoint I/O: round trip, atomic save, and every malformed input refused with a named reason."""

import builtins
import copy
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from metampc_drake.learning.bases import CosineBasis, NeuralBasis, SoRBasis
from metampc_drake.learning.checkpoint import (
    FORMAT, VERSION, CheckpointError, feature_model_from_checkpoint, load_checkpoint, make_checkpoint,
    save_checkpoint, validate_checkpoint)

D64 = torch.float64


def _ckpt(kind="sor", D=2):
    torch.manual_seed(0)
    if kind == "sor":
        basis = SoRBasis(torch.randn(4, 2, dtype=D64), lengthscale=0.5, outputscale=2.0, jitter=1e-8)
    elif kind == "neural":
        basis = NeuralBasis(2, 4, output_dim=D, hidden=(5, 3))
    else:
        basis = CosineBasis(omega=3.0)
    E = basis.num_features
    A = torch.randn(D, E, E, dtype=D64)
    return make_checkpoint(
        method={"sor": "mmpc", "neural": "alpaca", "cosine": "cosine"}[kind], system="test", basis=basis.spec(),
        prior_mean=torch.randn(D, E, dtype=D64), prior_cov=A @ A.mT + torch.eye(E, dtype=D64),
        noise_var=torch.full((D,), 0.01, dtype=D64), prior_rule="test rule",
        training={"objective": "x", "tasks": {"count": 2, "labels": ["a", "b"], "sizes": [3, 4]}, "steps": 5,
                  "seed": 1, "final_loss": -1.5, "seconds": 0.1, "param_count": 11, "history": [1.0, 0.5]})


def _assert_same(a, b):
    if torch.is_tensor(a):
        assert torch.is_tensor(b) and a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    else:
        assert a == b and type(a) is type(b)


@pytest.mark.parametrize("kind", ["sor", "neural", "cosine"])
def test_round_trip(tmp_path, kind):
    ck = _ckpt(kind, D=1 if kind == "cosine" else 2)
    path = save_checkpoint(ck, tmp_path / "sub" / "model.pt")
    assert path.exists()
    assert [p.name for p in path.parent.iterdir()] == ["model.pt"]  # no temp file left behind
    back = load_checkpoint(path)
    _assert_same(ck, back)
    assert back["format"] == FORMAT and back["version"] == 1  # no version-2 feature: version 1 is written
    fm = feature_model_from_checkpoint(path)
    assert fm.meta["method"] == ck["method"] and fm.prior_cov.shape == tuple(ck["prior"]["cov"].shape)
    np.testing.assert_array_equal(fm.noise_var, ck["noise_var"].numpy())


def test_failed_save_keeps_existing_file(tmp_path):
    path = tmp_path / "model.pt"
    save_checkpoint(_ckpt(), path)
    before = path.read_bytes()
    bad = _ckpt()
    bad["prior"]["mean"] = torch.zeros(3, 3, dtype=D64)
    with pytest.raises(CheckpointError):
        save_checkpoint(bad, path)

    class Boom:
        pass

    bad2 = _ckpt()
    bad2["training"]["oops"] = Boom()
    with pytest.raises(CheckpointError, match="training.oops"):
        save_checkpoint(bad2, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]


def test_missing_and_unreadable_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="directory"):
        load_checkpoint(tmp_path)
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty"):
        load_checkpoint(tmp_path / "empty.pt")
    (tmp_path / "junk.pt").write_bytes(b"this is not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(tmp_path / "junk.pt")


@pytest.mark.parametrize("frac", [0.1, 0.5, 0.95])
def test_truncated(tmp_path, frac):
    path = save_checkpoint(_ckpt(), tmp_path / "model.pt")
    data = path.read_bytes()
    cut = tmp_path / "cut.pt"
    cut.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(cut)


def _save_raw(obj, path):
    torch.save(obj, path)
    return path


def test_not_a_dict(tmp_path):
    with pytest.raises(CheckpointError, match="not a dict"):
        load_checkpoint(_save_raw([1, 2, 3], tmp_path / "list.pt"))


def test_wrong_format_name(tmp_path):
    ck = _ckpt()
    ck["format"] = "something.else"
    with pytest.raises(CheckpointError, match="wrong format name 'something.else'"):
        load_checkpoint(_save_raw(ck, tmp_path / "f.pt"))


def test_wrong_version(tmp_path):
    ck = _ckpt()
    ck["version"] = 3
    with pytest.raises(CheckpointError, match="version 3"):
        load_checkpoint(_save_raw(ck, tmp_path / "v.pt"))


@pytest.mark.parametrize("key", ["prior", "noise_var", "basis", "training"])
def test_missing_top_key(tmp_path, key):
    ck = _ckpt()
    del ck[key]
    with pytest.raises(CheckpointError, match=f"missing key '{key}'"):
        load_checkpoint(_save_raw(ck, tmp_path / "m.pt"))


@pytest.mark.parametrize("path", [("prior", "cov"), ("basis", "lengthscale"), ("training", "seed"), ("basis", "kind")])
def test_missing_nested_key(tmp_path, path):
    ck = _ckpt()
    del ck[path[0]][path[1]]
    with pytest.raises(CheckpointError, match=f"missing key '{path[0]}.{path[1]}'"):
        load_checkpoint(_save_raw(ck, tmp_path / "m.pt"))


@pytest.mark.parametrize("key,value,expected,got", [
    ("prior.mean", torch.zeros(2, 5, dtype=D64), "(2, 4)", "(2, 5)"),
    ("prior.cov", torch.zeros(2, 4, dtype=D64), "(2, 4, 4)", "(2, 4)"),
    ("noise_var", torch.ones(3, dtype=D64), "(2,)", "(3,)"),
    ("basis.Z", torch.zeros(4, 3, dtype=D64), "(4, 2)", "(4, 3)"),
])
def test_wrong_shape(tmp_path, key, value, expected, got):
    ck = _ckpt()
    a, b = key.split(".") if "." in key else (key, None)
    if b is None:
        ck[a] = value
    else:
        ck[a][b] = value
    with pytest.raises(CheckpointError) as ei:
        load_checkpoint(_save_raw(ck, tmp_path / "s.pt"))
    msg = str(ei.value)
    assert f"'{key}'" in msg and expected in msg and got in msg


def test_wrong_shape_neural_chain(tmp_path):
    ck = _ckpt("neural")
    ck["basis"]["weights"][1] = torch.zeros(3, 4, dtype=D64)  # previous layer has 5 outputs
    with pytest.raises(CheckpointError, match=r"basis.weights\[1\].*\(3, 5\).*\(3, 4\)"):
        load_checkpoint(_save_raw(ck, tmp_path / "n.pt"))


@pytest.mark.parametrize("where", ["prior.mean", "noise_var", "basis.Z", "basis.lengthscale", "training.final_loss"])
def test_nan_or_inf(tmp_path, where):
    ck = _ckpt()
    a, b = where.split(".") if "." in where else (where, None)
    if b is None:
        ck[a][0] = float("nan")
    elif torch.is_tensor(ck[a][b]):
        ck[a][b].view(-1)[0] = float("inf")
    else:
        ck[a][b] = float("nan")
    with pytest.raises(CheckpointError, match=f"'{where}'.*(NaN|not finite)"):
        load_checkpoint(_save_raw(ck, tmp_path / "nan.pt"))


def test_unknown_basis_kind(tmp_path):
    ck = _ckpt()
    ck["basis"]["kind"] = "wavelet"
    with pytest.raises(CheckpointError, match="unknown basis kind 'wavelet'"):
        load_checkpoint(_save_raw(ck, tmp_path / "k.pt"))


def test_non_positive_definite_prior(tmp_path):
    ck = _ckpt()
    ck["prior"]["cov"][1] = -torch.eye(4, dtype=D64)
    with pytest.raises(CheckpointError, match=r"prior.cov\[1\].*positive definite"):
        load_checkpoint(_save_raw(ck, tmp_path / "pd.pt"))


class _Payload:
    """A pickle that would create a marker file when unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.open, (self.marker, "w"))


def test_code_carrying_pickle_is_refused_and_not_executed(tmp_path):
    marker = tmp_path / "EXECUTED"
    ck = _ckpt()
    ck["training"]["payload"] = _Payload(marker)
    path = tmp_path / "evil.pt"
    torch.save(ck, path)  # __reduce__ runs here only to describe the call; nothing is opened
    assert not marker.exists()
    with pytest.raises(CheckpointError) as ei:
        load_checkpoint(path)
    msg = str(ei.value)
    assert "carries code" in msg and "weights_only" in msg and "open" in msg
    assert not marker.exists()
    # a bare pickle (legacy, non-zip) is refused the same way
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(CheckpointError, match="carries code"):
        load_checkpoint(raw)
    assert not marker.exists()
    # positive control: the payload is live under an unrestricted unpickler
    control = tmp_path / "CONTROL"
    f = pickle.loads(pickle.dumps(_Payload(control)))
    f.close()
    assert control.exists()


def test_validate_rejects_non_plain_types():
    ck = _ckpt()
    ck["prior"]["mean"] = np.zeros((2, 4))
    with pytest.raises(CheckpointError, match="prior.mean.*ndarray"):
        validate_checkpoint(ck)


def test_make_checkpoint_converts_numpy_and_fills_training():
    basis = SoRBasis(torch.zeros(2, 1, dtype=D64))
    ck = make_checkpoint(method="mmpc", system="s", basis=basis.spec(), prior_mean=np.zeros(2),
                         prior_cov=np.eye(2), noise_var=np.array([0.1]), prior_rule="r")
    assert ck["prior"]["mean"].shape == (1, 2) and ck["prior"]["cov"].shape == (1, 2, 2)
    assert ck["input_dim"] == 1 and ck["output_dim"] == 1 and ck["num_features"] == 2
    for k in ("objective", "tasks", "steps", "seed", "final_loss", "seconds", "param_count"):
        assert k in ck["training"]
    ck2 = copy.deepcopy(ck)
    ck2["num_features"] = 3
    with pytest.raises(CheckpointError, match="basis.Z"):
        validate_checkpoint(ck2)


def test_unreadable_permissions(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root can read anything")
    path = save_checkpoint(_ckpt(), tmp_path / "model.pt")
    path.chmod(0)
    try:
        with pytest.raises(CheckpointError, match="cannot read"):
            load_checkpoint(path)
    finally:
        path.chmod(0o600)


# ----------------------------------------------------------------------------- not a torch file

def test_non_torch_files_diagnosed(tmp_path):
    """A JSON or text file given as a checkpoint is named as such (not "pickle carries code")."""
    cases = {"track.json": (b'{"X": [0.0, 1.0], "Y": [2.0, 3.0]}', "looks like JSON"),
             "list.json": (b"  [1, 2, 3]", "looks like JSON"),
             "nested.json": (b"[[0.1, 0.2], []]", "looks like JSON"),
             "pyproject.toml": (b'[build-system]\nrequires = ["setuptools"]\n', "looks like text: '[build-system]"),
             "notes.txt": ("weights: see the README — ünïcode".encode(), "looks like text: 'weights"),
             "blob.bin": (bytes(range(256)) * 4, "unknown binary content")}
    for name, (data, kind) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(CheckpointError) as ei:
            load_checkpoint(tmp_path / name)
        msg = str(ei.value)
        assert f"is not a torch checkpoint ({kind}" in msg and "carries code" not in msg, msg
    # both torch formats still get through the sniffing: zip, and the legacy pickle
    ck = _ckpt()
    legacy = tmp_path / "legacy.pt"
    torch.save(ck, legacy, _use_new_zipfile_serialization=False)
    _assert_same(load_checkpoint(legacy), ck)


# ----------------------------------------------------------------------------- plausibility

SHIPPED = sorted((Path(__file__).parent.parent / "metampc_drake" / "data").glob("*.pt"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoints_are_plausible(path):
    ck = load_checkpoint(path)
    assert "output_scale" in ck["training"]["normalization"]
    bare = copy.deepcopy(ck)
    del bare["training"]["normalization"]  # the physical bound (race car) or no reference
    validate_checkpoint(bare)


def _race_car():
    return load_checkpoint(Path(__file__).parent.parent / "metampc_drake" / "data" / "race_car_mmpc.pt")


def _set(ck, key, fn):
    a, b = key.split(".") if "." in key else (key, None)
    if b is None:
        ck[a] = fn(ck[a])
    else:
        ck[a][b] = fn(ck[a][b])
    return ck


@pytest.mark.parametrize("key, fn, message", [
    ("prior.mean", lambda m: m * 1e30, r"'prior.mean' is implausible: the prior mean .* reaches [0-9.]+e\+29"),
    ("prior.cov", lambda c: c * 1e12, r"'prior.cov' is implausible: the prior standard deviation"),
    ("noise_var", lambda v: v * 1e12, r"'noise_var' is implausible: the noise standard deviation"),
    ("prior.mean", lambda m: m.index_fill(1, torch.tensor([3]), float("nan")), r"'prior.mean' contains NaN/inf"),
    ("noise_var", lambda v: -v, r"'noise_var' must be positive"),
    ("noise_var", lambda v: v * 0.0, r"'noise_var' must be positive"),
    ("prior.cov", lambda c: torch.stack([c[0], c[1] - 2 * torch.diag(torch.diagonal(c[1]))]),
     r"'prior.cov\[1\]' is not positive definite"),
], ids=["mean_x1e30", "cov_x1e12", "noise_x1e12", "mean_nan", "noise_negative", "noise_zero", "cov_negative"])
def test_implausible_race_car_checkpoint_refused(tmp_path, key, fn, message):
    path = _save_raw(_set(_race_car(), key, fn), tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=message) as ei:
        load_checkpoint(path)
    assert str(path) in str(ei.value)


def test_physical_bound_without_stored_scale(tmp_path):
    ck = _set(_race_car(), "prior.mean", lambda m: m * 1e30)
    del ck["training"]["normalization"]
    with pytest.raises(CheckpointError, match=r"'prior.mean' is implausible.*more than 100 x 1, the race-car's physical bound"):
        validate_checkpoint(ck)


def test_malformed_stored_scale_named():
    ck = _race_car()
    ck["training"]["normalization"]["output_scale"] = -ck["training"]["normalization"]["output_scale"]
    with pytest.raises(CheckpointError, match=r"'training.normalization.output_scale' must be positive"):
        validate_checkpoint(ck)


@pytest.mark.parametrize("amplitude, ok", [(99.0, True), (101.0, False)])
def test_plausibility_threshold_on_a_known_prior(amplitude, ok):
    """One SoR feature s²·exp(−x²/2ℓ²) at z = 0 with prior mean a: Φ(x)ᵀμ peaks at s²·a (x = 0), the
    prior std at s²·√Σ; against a stored output RMS of 1 and the factor 100."""
    s2, a = 2.0, amplitude / 2.0
    basis = {"kind": "sor", "Z": torch.zeros(1, 1, dtype=D64), "lengthscale": 0.5, "outputscale": s2, "jitter": 0.0}
    norm = {"input_shift": torch.zeros(1, dtype=D64), "input_scale_neural": torch.ones(1, dtype=D64),
            "output_scale": torch.ones(1, dtype=D64)}
    for mean, var in ((a, 1.0), (0.0, a ** 2)):
        kwargs = dict(method="mmpc", system="test", basis=basis, prior_mean=[[mean]], prior_cov=[[[var]]],
                      noise_var=[0.01], prior_rule="r", training={"normalization": norm})
        if ok:
            make_checkpoint(**kwargs)
        else:
            with pytest.raises(CheckpointError, match=f"reaches {amplitude:.3g} over inputs"):
                make_checkpoint(**kwargs)


def test_version_2_per_dimension_lengthscale_and_baselines(tmp_path):
    """Version 2 (docs/method.md "Checkpoint format"): a (d,) SoR lengthscale and ``baselines.linear``;
    written as version 2, read back to the bit, features by the per-dimension formula; a version-1
    dict may not carry a tensor lengthscale."""
    from metampc_drake.learning.baselines import fit_linear_baseline
    rng = np.random.default_rng(0)
    E, d, D = 3, 2, 2
    Z = torch.tensor(rng.normal(size=(E, d)))
    ell = torch.tensor([0.01, 3.0])
    tasks = [(rng.normal(size=(20, d)), rng.normal(size=(20, D))) for _ in range(3)]
    ck = make_checkpoint(method="mmpc", system="user", basis={"kind": "sor", "Z": Z, "lengthscale": ell,
                                                              "outputscale": 1.5, "jitter": 1e-8},
                         prior_mean=np.zeros((D, E)), prior_cov=np.stack([np.eye(E)] * D), noise_var=[0.1, 0.2],
                         prior_rule="test", baselines={"linear": fit_linear_baseline(tasks, 1.0, 0.0)})
    assert ck["version"] == VERSION == 2
    back = load_checkpoint(save_checkpoint(ck, tmp_path / "v2.pt"))
    _assert_same(ck, back)
    x = np.array([0.02, -1.0])
    phi = feature_model_from_checkpoint(back).features(x)
    by_hand = 1.5 * np.exp(-0.5 * (((x - Z.numpy()) / ell.numpy()) ** 2).sum(1))
    np.testing.assert_allclose(phi, by_hand, rtol=1e-13)
    old = dict(back, version=1)
    with pytest.raises(CheckpointError, match="basis.lengthscale"):
        validate_checkpoint(old)
    bad = dict(back, baselines={"linear": dict(back["baselines"]["linear"], shift=torch.zeros(3))})
    with pytest.raises(CheckpointError, match="baselines.linear.shift"):
        validate_checkpoint(bad)

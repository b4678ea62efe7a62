"""Feature checkpoints: one ``torch.save`` of a plain dict (docs/method.md, "Checkpoint format").

Layout (format ``metampc_drake.features``, version 1)::

    {"format": str, "version": 1, "method": str, "system": str,
     "basis": {"kind": "cosine", "omega": float, "Ts": float}
            | {"kind": "sor", "Z": (E, d), "lengthscale": float, "outputscale": float, "jitter": float}
            | {"kind": "neural", "weights": [(h1, d), ..., (E, h_L)], "biases": [(h1,), ..., (E,)]},
     "input_dim": d, "output_dim": D, "num_features": E,
     "prior": {"mean": (D, E), "cov": (D, E, E), "rule": str},   # the online (meta-test) prior of α
     "noise_var": (D,),
     "training": {"objective", "tasks", "steps", "seed", "final_loss", "seconds", "param_count", ...}}

Everything is in original (unnormalized) units: ``basis`` evaluated by the numpy featuremap on raw
inputs gives Φ, and Φᵀα with α from ``prior`` is the residual in raw output units.  Only tensors,
numbers, strings, None and lists/dicts of those are allowed, so ``torch.load(weights_only=True)``
reads it without executing anything.

Plausibility (:func:`check_plausible`, part of validation): over the input range the prior
predictive mean |Φ(x)ᵀμ| and standard deviation √(Φ(x)ᵀΣΦ(x)), and the noise standard deviation
σ, must stay within :data:`PLAUSIBLE_FACTOR` (100) times a reference output scale: the RMS of the
training outputs (``training.normalization.output_scale``) when stored, else the physical bound of
the system (:data:`PHYSICAL_OUTPUT_BOUND`: the 1:43 race car's tire forces stay below ~1 N).  The
input range is the training inputs' mean ± 4 standard deviations (``training.normalization``), else
the inducing points ± 3 lengthscales (SoR), else the unit box.  A checkpoint with neither reference
is checked for finiteness and positivity only.
"""

from __future__ import annotations

import math
import os
import pickle
import struct
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from .files import write_atomically
from .featuremap import CosineFeatures, FeatureMap, FeatureModel, NeuralFeatures, SoRFeatures

FORMAT = "metampc_drake.features"
#: the newest version (written where its features are used, else 1); :data:`VERSIONS` are read
VERSION = 2
VERSIONS = (1, 2)
BASIS_KINDS = ("cosine", "sor", "neural")
TOP_KEYS = ("format", "version", "method", "system", "basis", "input_dim", "output_dim", "num_features",
            "prior", "noise_var", "training")
TRAINING_KEYS = ("objective", "tasks", "steps", "seed", "final_loss", "seconds", "param_count")
BASIS_KEYS = {"cosine": ("omega", "Ts"), "sor": ("Z", "lengthscale", "outputscale", "jitter"),
              "neural": ("weights", "biases")}


#: prior mean / std and noise std may reach this many times the reference output scale
PLAUSIBLE_FACTOR = 100.0
#: reference output scale by system when a checkpoint stores none (raw output units)
PHYSICAL_OUTPUT_BOUND = {"race-car": 1.0}  # tire force of the 1:43 car, N


class CheckpointError(ValueError):
    """A checkpoint file or dict that cannot be used; the message names the problem."""


# ----------------------------------------------------------------------------- construction

def _plain(obj):
    """numpy -> torch, tuples -> lists, numpy scalars -> Python numbers (recursively)."""
    if isinstance(obj, np.ndarray):
        return torch.as_tensor(obj.astype(float) if obj.dtype.kind in "fiub" else obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if torch.is_tensor(obj):
        return obj.detach().cpu().clone()
    return obj


def make_checkpoint(*, method: str, system: str, basis: dict, prior_mean, prior_cov, noise_var,
                    prior_rule: str, training: dict | None = None, baselines: dict | None = None) -> dict:
    """Assemble and validate a checkpoint dict (missing ``training`` entries get neutral defaults)."""
    basis = _plain(basis)
    mean = torch.as_tensor(_plain(prior_mean), dtype=torch.float64)
    E = mean.shape[-1]
    mean = mean.reshape(-1, E)
    D = mean.shape[0]
    cov = torch.as_tensor(_plain(prior_cov), dtype=torch.float64).reshape(D, E, E)
    nv = torch.as_tensor(_plain(noise_var), dtype=torch.float64).reshape(D)
    if basis.get("kind") == "sor":
        d = torch.as_tensor(basis["Z"]).reshape(E, -1).shape[1]
    elif basis.get("kind") == "neural":
        d = torch.as_tensor(basis["weights"][0]).shape[1]
    else:
        d = 1
    train = {"objective": "none", "tasks": {"count": 0, "labels": [], "sizes": []}, "steps": 0, "seed": 0,
             "final_loss": 0.0, "seconds": 0.0, "param_count": 0}
    train.update(_plain(training or {}))
    # version 2 only where a version-2 feature is used (docs/method.md "Checkpoint format"): the
    # package's own systems keep writing files that version-1 readers take
    v2 = baselines is not None or (basis.get("kind") == "sor" and torch.is_tensor(basis.get("lengthscale")))
    ckpt = {"format": FORMAT, "version": VERSION if v2 else 1, "method": str(method), "system": str(system), "basis": basis,
            "input_dim": int(d), "output_dim": int(D), "num_features": int(E),
            "prior": {"mean": mean, "cov": cov, "rule": str(prior_rule)}, "noise_var": nv, "training": train}
    if baselines is not None:
        ckpt["baselines"] = _plain(baselines)
    return validate_checkpoint(ckpt)


# ----------------------------------------------------------------------------- validation

def _check_plain(obj, key):
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return
    if torch.is_tensor(obj):
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{key}[{i}]")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise CheckpointError(f"key {k!r} under '{key}' is not a string")
            _check_plain(v, f"{key}.{k}" if key else k)
        return
    raise CheckpointError(f"'{key}' holds a {type(obj).__name__}; only tensors, numbers, strings and lists/dicts of those are allowed")


def _check_finite(obj, key):
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, float) and not math.isfinite(obj):
        raise CheckpointError(f"'{key}' is not finite (NaN/inf): {obj}")
    if torch.is_tensor(obj) and (obj.is_floating_point() or obj.is_complex()):
        if not bool(torch.isfinite(obj).all()):
            raise CheckpointError(f"'{key}' contains NaN/inf")
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_finite(v, f"{key}[{i}]")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{key}.{k}" if key else k)


def _require(d: dict, keys, where: str):
    for k in keys:
        if k not in d:
            name = f"{where}.{k}" if where else k
            raise CheckpointError(f"missing key '{name}'")


def _dict(obj, key):
    if not isinstance(obj, dict):
        raise CheckpointError(f"'{key}' must be a dict, got {type(obj).__name__}")
    return obj


def _int(obj, key, minimum=None):
    if torch.is_tensor(obj) and obj.numel() == 1 and not obj.is_floating_point():
        obj = int(obj)
    if isinstance(obj, bool) or not isinstance(obj, int):
        raise CheckpointError(f"'{key}' must be an integer, got {type(obj).__name__}")
    if minimum is not None and obj < minimum:
        raise CheckpointError(f"'{key}' must be >= {minimum}, got {obj}")
    return obj


def _num(obj, key, positive=False, nonneg=False):
    if torch.is_tensor(obj):
        if obj.numel() != 1:
            raise CheckpointError(f"wrong shape for '{key}': expected a scalar, got {tuple(obj.shape)}")
        obj = float(obj)
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        raise CheckpointError(f"'{key}' must be a number, got {type(obj).__name__}")
    obj = float(obj)
    if not math.isfinite(obj):
        raise CheckpointError(f"'{key}' is not finite (NaN/inf): {obj}")
    if positive and not obj > 0:
        raise CheckpointError(f"'{key}' must be positive, got {obj}")
    if nonneg and obj < 0:
        raise CheckpointError(f"'{key}' must be non-negative, got {obj}")
    return obj


def _str(obj, key):
    if not isinstance(obj, str):
        raise CheckpointError(f"'{key}' must be a string, got {type(obj).__name__}")
    return obj


def _tensor(obj, key, shape):
    if not torch.is_tensor(obj):
        raise CheckpointError(f"'{key}' must be a tensor, got {type(obj).__name__}")
    if not obj.is_floating_point():
        raise CheckpointError(f"'{key}' must be a floating-point tensor, got dtype {obj.dtype}")
    if tuple(obj.shape) != tuple(shape):
        raise CheckpointError(f"wrong shape for '{key}': expected {tuple(shape)}, got {tuple(obj.shape)}")
    return obj


def validate_checkpoint(ckpt) -> dict:
    """Check a checkpoint dict completely; return it unchanged or raise :class:`CheckpointError`."""
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"checkpoint is not a dict (got {type(ckpt).__name__})")
    if "format" not in ckpt:
        raise CheckpointError("missing key 'format'")
    if ckpt["format"] != FORMAT:
        raise CheckpointError(f"wrong format name {ckpt['format']!r} (expected {FORMAT!r})")
    if "version" not in ckpt:
        raise CheckpointError("missing key 'version'")
    if isinstance(ckpt["version"], bool) or ckpt["version"] not in VERSIONS:
        raise CheckpointError(f"unsupported checkpoint version {ckpt['version']!r} (expected one of "
                              f"{', '.join(map(str, VERSIONS))})")
    _require(ckpt, TOP_KEYS, "")
    _check_plain(ckpt, "")
    _check_finite(ckpt, "")

    _str(ckpt["method"], "method")
    _str(ckpt["system"], "system")
    d = _int(ckpt["input_dim"], "input_dim", 1)
    D = _int(ckpt["output_dim"], "output_dim", 1)
    E = _int(ckpt["num_features"], "num_features", 1)

    basis = _dict(ckpt["basis"], "basis")
    _require(basis, ("kind",), "basis")
    kind = basis["kind"]
    if kind not in BASIS_KINDS:
        raise CheckpointError(f"unknown basis kind {kind!r} (expected one of {', '.join(BASIS_KINDS)})")
    _require(basis, BASIS_KEYS[kind], "basis")
    if kind == "cosine":
        _num(basis["omega"], "basis.omega")
        _num(basis["Ts"], "basis.Ts", positive=True)
        if E != 1 or d != 1:
            raise CheckpointError(f"cosine basis needs num_features = input_dim = 1, got num_features={E}, input_dim={d}")
    elif kind == "sor":
        _tensor(basis["Z"], "basis.Z", (E, d))
        if torch.is_tensor(basis["lengthscale"]) and ckpt["version"] >= 2:
            ell = _tensor(basis["lengthscale"], "basis.lengthscale", (d,))
            if not bool((ell > 0).all()):
                raise CheckpointError("'basis.lengthscale' must be positive")
        else:
            _num(basis["lengthscale"], "basis.lengthscale", positive=True)
        _num(basis["outputscale"], "basis.outputscale", positive=True)
        _num(basis["jitter"], "basis.jitter", nonneg=True)
    else:
        W, b = basis["weights"], basis["biases"]
        if not isinstance(W, (list, tuple)) or not isinstance(b, (list, tuple)):
            raise CheckpointError("'basis.weights' and 'basis.biases' must be lists of tensors")
        if len(W) == 0 or len(W) != len(b):
            raise CheckpointError(f"neural basis needs as many biases as weights (>= 1), got {len(W)} weights, {len(b)} biases")
        fan_in = d
        for i, (Wi, bi) in enumerate(zip(W, b)):
            if not torch.is_tensor(Wi) or Wi.dim() != 2:
                raise CheckpointError(f"'basis.weights[{i}]' must be a 2-D tensor")
            out = E if i == len(W) - 1 else Wi.shape[0]
            _tensor(Wi, f"basis.weights[{i}]", (out, fan_in))
            _tensor(bi, f"basis.biases[{i}]", (out,))
            fan_in = out

    prior = _dict(ckpt["prior"], "prior")
    _require(prior, ("mean", "cov", "rule"), "prior")
    _tensor(prior["mean"], "prior.mean", (D, E))
    cov = _tensor(prior["cov"], "prior.cov", (D, E, E))
    _str(prior["rule"], "prior.rule")
    c64 = cov.to(torch.float64)
    if not torch.allclose(c64, c64.transpose(-1, -2), rtol=1e-9, atol=1e-12 * float(c64.abs().max().clamp_min(1e-300))):
        raise CheckpointError("'prior.cov' is not symmetric")
    _, info = torch.linalg.cholesky_ex(c64)
    if bool((info != 0).any()):
        bad = int(torch.nonzero(info)[0])
        raise CheckpointError(f"'prior.cov[{bad}]' is not positive definite")
    nv = _tensor(ckpt["noise_var"], "noise_var", (D,))
    if not bool((nv > 0).all()):
        raise CheckpointError("'noise_var' must be positive")

    training = _dict(ckpt["training"], "training")
    _require(training, TRAINING_KEYS, "training")
    _str(training["objective"], "training.objective")
    _int(training["steps"], "training.steps", 0)
    _int(training["seed"], "training.seed")
    _num(training["final_loss"], "training.final_loss")
    _num(training["seconds"], "training.seconds", nonneg=True)
    _int(training["param_count"], "training.param_count", 0)
    if "baselines" in ckpt:
        _check_baselines(ckpt["baselines"], d, D)
    check_plausible(ckpt)
    return ckpt


def _check_baselines(entry, d: int, D: int):
    """``baselines.linear`` (version 2): shift, scale (d,), prior mean (D, d+1), cov (D, d+1, d+1)
    positive definite, noise_var (D,) positive."""
    entry = _dict(entry, "baselines")
    if "linear" not in entry:
        return
    lin = _dict(entry["linear"], "baselines.linear")
    _require(lin, ("shift", "scale", "prior", "noise_var"), "baselines.linear")
    _tensor(lin["shift"], "baselines.linear.shift", (d,))
    if not bool((_tensor(lin["scale"], "baselines.linear.scale", (d,)) > 0).all()):
        raise CheckpointError("'baselines.linear.scale' must be positive")
    prior = _dict(lin["prior"], "baselines.linear.prior")
    _require(prior, ("mean", "cov", "rule"), "baselines.linear.prior")
    _tensor(prior["mean"], "baselines.linear.prior.mean", (D, d + 1))
    cov = _tensor(prior["cov"], "baselines.linear.prior.cov", (D, d + 1, d + 1)).to(torch.float64)
    if bool((torch.linalg.cholesky_ex(cov)[1] != 0).any()):
        raise CheckpointError("'baselines.linear.prior.cov' is not positive definite")
    if not bool((_tensor(lin["noise_var"], "baselines.linear.noise_var", (D,)) > 0).all()):
        raise CheckpointError("'baselines.linear.noise_var' must be positive")


def _reference_scale(ckpt):
    """(scale per output (D,), where it comes from) or None: see the module docstring."""
    norm = ckpt["training"].get("normalization")
    D = ckpt["output_dim"]
    if isinstance(norm, dict) and "output_scale" in norm:
        key = "training.normalization.output_scale"
        c = norm["output_scale"]
        c = c.detach().to(torch.float64).reshape(-1).numpy() if torch.is_tensor(c) else np.atleast_1d(
            np.asarray(_num(c, key), dtype=float))
        if c.size not in (1, D):
            raise CheckpointError(f"wrong shape for '{key}': expected 1 or {D} entries, got {c.size}")
        if not (np.isfinite(c).all() and (c > 0).all()):
            raise CheckpointError(f"'{key}' must be positive and finite, got {c.tolist()}")
        return np.broadcast_to(c, (D,)), f"the training outputs' RMS ({key})"
    bound = PHYSICAL_OUTPUT_BOUND.get(ckpt["system"])
    if bound is not None:
        return np.full(D, bound), f"the {ckpt['system']}'s physical bound"
    return None


def _input_points(ckpt) -> np.ndarray:
    """Points covering the input range (see the module docstring), (N, d)."""
    d, basis = ckpt["input_dim"], ckpt["basis"]
    norm = ckpt["training"].get("normalization")
    lo = hi = None
    if isinstance(norm, dict) and "input_shift" in norm and "input_scale_neural" in norm:
        key = "training.normalization"
        shift = _np(norm["input_shift"]).reshape(-1)
        scale = _np(norm["input_scale_neural"]).reshape(-1)
        if shift.shape != (d,) or scale.shape != (d,):
            raise CheckpointError(f"wrong shape for '{key}.input_shift' / '{key}.input_scale_neural': "
                                  f"expected ({d},), got {shift.shape} / {scale.shape}")
        if not (np.isfinite(shift).all() and np.isfinite(scale).all() and (scale > 0).all()):
            raise CheckpointError(f"'{key}.input_shift' / '{key}.input_scale_neural' must be finite "
                                  "(and the scale positive)")
        lo, hi = shift - 4.0 * scale, shift + 4.0 * scale
    elif basis["kind"] == "sor":
        Z, ell = _np(basis["Z"]).reshape(-1, d), _np(basis["lengthscale"])
        lo, hi = Z.min(axis=0) - 3.0 * ell, Z.max(axis=0) + 3.0 * ell
    else:
        lo, hi = -np.ones(d), np.ones(d)
    if d == 1:
        return np.linspace(lo, hi, 401).reshape(-1, 1)
    u = np.random.default_rng(0).uniform(size=(400, d))
    corners = np.array(np.meshgrid(*[[0.0, 0.5, 1.0]] * min(d, 6))).reshape(min(d, 6), -1).T
    if d > 6:
        corners = np.hstack([corners, np.full((len(corners), d - 6), 0.5)])
    return lo + (hi - lo) * np.vstack([u, corners])


def check_plausible(ckpt) -> None:
    """Refuse a prior or noise out of all proportion to the data (see the module docstring); the
    message names the field.  Called by :func:`validate_checkpoint` on a structurally valid dict."""
    ref = _reference_scale(ckpt)
    if ref is None:
        return
    ref, source = ref
    limit = PLAUSIBLE_FACTOR * ref
    X = _input_points(ckpt)
    mean, cov = _np(ckpt["prior"]["mean"]), _np(ckpt["prior"]["cov"])
    with np.errstate(all="ignore"):
        Phi = features_from_spec(ckpt["basis"]).batch(X)
        m = np.abs(Phi @ mean.T)  # (N, D)
        sd = np.sqrt(np.abs(np.einsum("ne,def,nf->nd", Phi, cov, Phi)))
    noise_sd = np.sqrt(_np(ckpt["noise_var"]))
    where = f"over inputs [{', '.join(f'{v:.3g}' for v in X.min(0))}] .. [{', '.join(f'{v:.3g}' for v in X.max(0))}]"
    for key, what, value in (("prior.mean", "prior mean |Φ(x)ᵀμ|", np.max(m, axis=0)),
                             ("prior.cov", "prior standard deviation √(Φ(x)ᵀΣΦ(x))", np.max(sd, axis=0)),
                             ("noise_var", "noise standard deviation", noise_sd)):
        bad = ~(value <= limit)  # NaN counts as implausible
        if bad.any():
            k = int(np.argmax(bad))
            raise CheckpointError(
                f"'{key}' is implausible: the {what} of output {k} reaches {value[k]:.3g}"
                f"{' ' + where if key != 'noise_var' else ''}, more than {PLAUSIBLE_FACTOR:g} x "
                f"{ref[k]:.3g}, {source}")


# ----------------------------------------------------------------------------- file I/O

def save_checkpoint(ckpt: dict, path) -> Path:
    """Validate, then write atomically: ``torch.save`` to a temp file in the same folder, then ``os.replace``."""
    validate_checkpoint(ckpt)
    return write_atomically(path, lambda f: torch.save(ckpt, f))


def _not_torch(head: bytes):
    """What the first bytes of a file look like if not a ``torch.save`` file (zip archive, or a
    legacy pickle: protocol byte 0x80 then 2..5), else None."""
    if head.startswith(b"PK") or (len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5):
        return None
    text = head.lstrip()
    first, second = text[:1], text[1:].lstrip()[:1]
    if first == b"{" or (first == b"[" and second and second in b'{["]-0123456789'):
        return "looks like JSON"  # an object or an array of values (a TOML/INI "[section]" is text)
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 3:  # not merely a character cut at the end of the sample
            return f"unknown binary content starting with {head[:8]!r}"
    return f"looks like text: {head[:40].decode('utf-8', 'replace')!r}"


def load_checkpoint(path) -> dict:
    """``torch.load(path, weights_only=True)`` plus :func:`validate_checkpoint`; errors are :class:`CheckpointError`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint file not found: {path}")
    if path.is_dir():
        raise CheckpointError(f"checkpoint path is a directory, not a file: {path}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint path is not a regular file: {path}")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint file {path}: {e}") from e
    if size == 0:
        raise CheckpointError(f"checkpoint file {path} is empty (truncated?)")
    if head.startswith(b"PK") and not zipfile.is_zipfile(path):
        raise CheckpointError(f"checkpoint file {path} is truncated: its zip archive has no central directory")
    kind = _not_torch(head)
    if kind:
        raise CheckpointError(f"checkpoint file {path} is not a torch checkpoint ({kind}): corrupted or the "
                              "wrong file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        msg = str(e)
        if "Weights only load failed" in msg or "weights_only" in msg.lower():
            m = re.search(r"Unsupported global: GLOBAL (\S+)", msg)
            what = f"global '{m.group(1)}'" if m else "a construct outside the allowed plain types"
            raise CheckpointError(
                f"checkpoint file {path} refused: its pickle carries code or non-plain objects ({what}); "
                "torch.load(weights_only=True) rejected it and nothing in it was executed") from None
        raise CheckpointError(f"checkpoint file {path} is corrupted or truncated: {msg.splitlines()[0] if msg else e!r}") from None
    except (EOFError, RuntimeError, OSError, ValueError, KeyError, IndexError, struct.error) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise CheckpointError(f"checkpoint file {path} is truncated or corrupted: {first}") from None
    try:
        return validate_checkpoint(obj)
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None


# ----------------------------------------------------------------------------- run-time model

def _np(x):
    return x.detach().cpu().numpy().astype(float) if torch.is_tensor(x) else np.asarray(x, dtype=float)


def _to_python(obj):
    if torch.is_tensor(obj):
        return obj.detach().cpu().numpy()
    if isinstance(obj, dict):
        return {k: _to_python(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_python(v) for v in obj]
    return obj


def features_from_spec(basis: dict) -> FeatureMap:
    """Numpy featuremap of a checkpoint ``basis`` entry."""
    kind = basis["kind"]
    if kind == "cosine":
        return CosineFeatures(float(basis["omega"]), float(basis["Ts"]))
    if kind == "sor":
        ell = basis["lengthscale"]
        ell = _np(ell) if torch.is_tensor(ell) else float(ell)
        return SoRFeatures(_np(basis["Z"]), ell, float(basis["outputscale"]))
    if kind == "neural":
        return NeuralFeatures([_np(W) for W in basis["weights"]], [_np(b) for b in basis["biases"]])
    raise CheckpointError(f"unknown basis kind {kind!r}")


def feature_model_from_checkpoint(ckpt) -> FeatureModel:
    """Run-time :class:`FeatureModel` (numpy featuremap, online prior, σ²) of a checkpoint dict or path."""
    if isinstance(ckpt, (str, os.PathLike)):
        ckpt = load_checkpoint(ckpt)
    validate_checkpoint(ckpt)
    meta = {"format": ckpt["format"], "version": ckpt["version"], "method": ckpt["method"],
            "system": ckpt["system"], "prior_rule": ckpt["prior"]["rule"], "basis": _to_python(ckpt["basis"]),
            "training": _to_python(ckpt["training"])}
    return FeatureModel(features_from_spec(ckpt["basis"]), _np(ckpt["prior"]["mean"]), _np(ckpt["prior"]["cov"]),
                        _np(ckpt["noise_var"]), meta)

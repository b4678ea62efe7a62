"""The set-up of a Monte Carlo evaluation (paper Fig. "car_lap_rmse"): a :class:`RaceConfig` (its
``seed`` the first noise seed, one lap: the RMSE is of lap 1) with the methods raced, the number of
realizations and the learned methods' checkpoints.  The same dotted paths as a race's
(``mpcc.rti.iterations``), so ``--set`` means the same in ``metampc race`` and ``evaluate``; it
prints as the TOML an evaluation directory keeps (``DIR/config.toml``, :mod:`.evaluate`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..config.fields import setting
from .race import CONTROLLERS, LEARNED
from .race_config import RaceConfig

__all__ = ["EvaluationConfig", "DEFAULT_METHODS", "HEADER", "RACE_HEADER", "changed_paths"]

DEFAULT_METHODS = ("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca")
#: the comment at the top of ``metampc evaluate --print-config`` and of ``DIR/config.toml``
HEADER = ("metampc evaluate's configuration: `metampc evaluate --config THIS_FILE --out DIR` runs it again\n"
          "(precedence: defaults < --config < the flags < --set KEY=VALUE; docs/race_car.md)")
#: the comment at the top of ``metampc race --print-config``
RACE_HEADER = ("metampc race's configuration: `metampc race --config THIS_FILE` races it again (the controller\n"
               "and its checkpoint are flags; precedence: defaults < --config < the flags < --set KEY=VALUE;\n"
               "docs/race_car.md)")


@dataclass(frozen=True)
class EvaluationConfig(RaceConfig):
    """A race's configuration, and what an evaluation adds to it (docs/race_car.md, "An
    evaluation's configuration")."""

    laps: int = setting(1, kind=int, lo=1, hi=1, doc="laps to race: 1 (the RMSE is of lap 1)")
    methods: tuple = setting(DEFAULT_METHODS, kind=tuple, item=str, choices=CONTROLLERS,
                             doc="the controllers raced against the ground truth on every noise seed")
    realizations: int = setting(20, kind=int, lo=1, hi=100_000, doc="noise seeds seed..seed+realizations−1 (a "
                                "resumed evaluation may ask for more or fewer)")
    checkpoints: dict = setting(kind=dict, default_factory=dict, default_text="{} (the shipped ones)",
                                doc="a learned method's tire checkpoint by method (method = \"PATH\"; default: the "
                                    "shipped one)")

    def check(self):
        super().check()
        for method, path in self.checkpoints.items():
            if method not in LEARNED or method not in self.methods:
                raise ValueError(f"checkpoints.{method}: not one of the learned methods evaluated "
                                 f"({', '.join(m for m in self.methods if m in LEARNED) or 'none'})")
            if not isinstance(path, str) or not path:
                raise ValueError(f"checkpoints.{method} must be a file name, got {path!r}")

    def race_config(self) -> RaceConfig:
        """The :class:`RaceConfig` part (what every realization races, its seed the first)."""
        return RaceConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(RaceConfig)})


def changed_paths(a, b, prefix: str = "") -> list:
    """The dotted paths (as ``--set`` takes them) of the settings whose values differ between the
    plain values (``to_dict``) ``a`` and ``b``."""
    out = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out += changed_paths(x, y, f"{prefix}{key}.")
        elif x != y:
            out.append(f"{prefix}{key}")
    return out

"""Model predictive contouring control of the race car (paper §4.2; Liniger, Domahidi & Morari
2015) with learned tire features: the NLP as a Drake MathematicalProgram built once and updated in
place, the real-time iteration as QPs in stage form.

One module per responsibility: :mod:`.settings` (weights, bounds, option groups), :mod:`.layout`
(the plan's variables), :mod:`.model` (the prediction model and its RK4 discretization),
:mod:`.contouring` (the track linearization), :mod:`.program` (the NLP's MathematicalProgram),
:mod:`.rti_qp` (the RTI's QP in stage form), :mod:`.guesses` (cold start, shift, preparation),
:mod:`.strategies` (RTI and NLP solves), :mod:`.controller` (:class:`Mpcc`).  The formulation is in
docs/mpcc.md.
"""

from ..solution import MpccSolution
from .contouring import TrackLinearization, linearize_track
from .controller import Mpcc, ground_truth_mpcc
from .guesses import Preparation
from .layout import PlanLayout
from .model import FeatureBicycle
from .program import MpccProgram
from .settings import (DEFAULT_IPOPT_OPTIONS, DEFAULT_QP_OPTIONS, DEFAULT_QP_WARM_START,
                       DEFAULT_SNOPT_OPTIONS, QP_SOLVERS, SOLVERS, ColdStart,
                       MpccBounds, MpccSettings, MpccWeights, NlpOptions, RtiOptions,
                       default_solver_options)
from .strategies import NlpStrategy, RtiStrategy, SolveStrategy

__all__ = [
    "Mpcc", "ground_truth_mpcc", "MpccSolution", "MpccSettings", "MpccWeights", "MpccBounds",
    "NlpOptions", "RtiOptions", "ColdStart", "FeatureBicycle", "MpccProgram", "PlanLayout", "TrackLinearization",
    "linearize_track", "Preparation", "SolveStrategy", "NlpStrategy", "RtiStrategy",
    "SOLVERS", "QP_SOLVERS", "DEFAULT_SNOPT_OPTIONS", "DEFAULT_IPOPT_OPTIONS", "DEFAULT_QP_OPTIONS",
    "DEFAULT_QP_WARM_START", "default_solver_options",
]

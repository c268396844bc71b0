"""formation_jax: satellite formation flying under J2, in JAX.

Public names are imported on first use (PEP 562), so `import formation_jax` and the
`formation-jax --help` command line do not pay for importing JAX, diffrax and optax
until something needs them. The `TYPE_CHECKING` block below is the public API: type
checkers and documentation tools read it as plain imports, and `__getattr__` resolves
the same names lazily from it at run time.
"""

import ast as _ast
import importlib as _importlib
import pathlib as _pathlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

if TYPE_CHECKING:
    from ._body import EARTH as EARTH
    from ._body import Body as Body
    from ._cache import default_cache_dir as default_cache_dir
    from ._cache import enable_compilation_cache as enable_compilation_cache
    from ._control import DiscreteControl as DiscreteControl
    from ._control import control_matrix as control_matrix
    from ._control import controlled_system as controlled_system
    from ._control import discretize_control as discretize_control
    from ._conventions import LOCAL_FRAMES as LOCAL_FRAMES
    from ._conventions import local_frame_rotation as local_frame_rotation
    from ._conventions import relative_from_frame as relative_from_frame
    from ._conventions import relative_to_frame as relative_to_frame
    from ._covariance import CovariancePrediction as CovariancePrediction
    from ._covariance import linear_covariance as linear_covariance
    from ._covariance import predict_covariance as predict_covariance
    from ._covariance import second_order_moments as second_order_moments
    from ._design import DesignResult as DesignResult
    from ._design import GeometryError as GeometryError
    from ._design import bounded_pco as bounded_pco
    from ._design import design_bounded as design_bounded
    from ._disturbance import AbstractDisturbance as AbstractDisturbance
    from ._disturbance import ConstantThrust as ConstantThrust
    from ._disturbance import DisturbanceFrame as DisturbanceFrame
    from ._disturbance import Drag as Drag
    from ._disturbance import ExponentialDensity as ExponentialDensity
    from ._disturbance import FeedbackThrust as FeedbackThrust
    from ._disturbance import FormationDisturbance as FormationDisturbance
    from ._disturbance import PiecewiseExponentialDensity as PiecewiseExponentialDensity
    from ._disturbance import PiecewiseThrust as PiecewiseThrust
    from ._disturbance import ZonalHarmonics as ZonalHarmonics
    from ._drift import Drift as Drift
    from ._drift import FittedGeometry as FittedGeometry
    from ._drift import anomalistic_period as anomalistic_period
    from ._drift import drift as drift
    from ._drift import trajectory_drift as trajectory_drift
    from ._dynamics import FormationState as FormationState
    from ._dynamics import LeaderTerms as LeaderTerms
    from ._dynamics import disturbed_formation_field as disturbed_formation_field
    from ._dynamics import follower_derivative as follower_derivative
    from ._dynamics import follower_field as follower_field
    from ._dynamics import formation_field as formation_field
    from ._dynamics import leader_derivative as leader_derivative
    from ._dynamics import leader_field as leader_field
    from ._dynamics import leader_terms as leader_terms
    from ._elements import eci_to_elements as eci_to_elements
    from ._elements import elements_to_eci as elements_to_eci
    from ._elements import leader_elements as leader_elements
    from ._elements import leader_from_elements as leader_from_elements
    from ._elements import leader_mean_motion as leader_mean_motion
    from ._fidelity import FidelityStudy as FidelityStudy
    from ._fidelity import ModelFidelity as ModelFidelity
    from ._fidelity import fidelity_study as fidelity_study
    from ._fidelity import predict_relative as predict_relative
    from ._frames import eci_from_leader as eci_from_leader
    from ._frames import leader_from_eci as leader_from_eci
    from ._frames import lvlh_to_eci_matrix as lvlh_to_eci_matrix
    from ._geometry import RelativeOrbit as RelativeOrbit
    from ._geometry import along_track as along_track
    from ._geometry import evenly_phased_pco as evenly_phased_pco
    from ._geometry import formation as formation
    from ._geometry import gco as gco
    from ._geometry import in_plane_ellipse as in_plane_ellipse
    from ._geometry import pco as pco
    from ._initial_conditions import hcw_initial_conditions as hcw_initial_conditions
    from ._initial_conditions import initial_conditions as initial_conditions
    from ._initial_conditions import j2_invariant_conditions as j2_invariant_conditions
    from ._initial_conditions import j2_invariant_delta_a_circular as j2_invariant_delta_a_circular
    from ._initial_conditions import (
        mean_element_initial_conditions as mean_element_initial_conditions,
    )
    from ._initial_conditions import ss_initial_conditions as ss_initial_conditions
    from ._invariants import orbital_energy as orbital_energy
    from ._invariants import polar_angular_momentum as polar_angular_momentum
    from ._linear import LinearSTM as LinearSTM
    from ._linear import linear_field as linear_field
    from ._linear import linear_stm as linear_stm
    from ._linear import system_matrix as system_matrix
    from ._mean_elements import j2_secular_rates as j2_secular_rates
    from ._mean_elements import mean_to_osculating as mean_to_osculating
    from ._mean_elements import mean_to_true_anomaly as mean_to_true_anomaly
    from ._mean_elements import osculating_to_mean as osculating_to_mean
    from ._mean_elements import true_to_mean_anomaly as true_to_mean_anomaly
    from ._montecarlo import FAIL_INPUT as FAIL_INPUT
    from ._montecarlo import FAIL_NONFINITE as FAIL_NONFINITE
    from ._montecarlo import FAIL_SOLVER as FAIL_SOLVER
    from ._montecarlo import FAIL_SURFACE as FAIL_SURFACE
    from ._montecarlo import GaussianSampler as GaussianSampler
    from ._montecarlo import MonteCarloResult as MonteCarloResult
    from ._montecarlo import failure_reasons as failure_reasons
    from ._montecarlo import gaussian_sampler as gaussian_sampler
    from ._montecarlo import monte_carlo as monte_carlo
    from ._oem import OemEphemeris as OemEphemeris
    from ._oem import read_oem as read_oem
    from ._oem import trajectory_from_oem as trajectory_from_oem
    from ._oem import write_oem as write_oem
    from ._propagate import Trajectory as Trajectory
    from ._propagate import propagate as propagate
    from ._reconfigure import Reconfiguration as Reconfiguration
    from ._reconfigure import pco_delta_v_lower_bound as pco_delta_v_lower_bound
    from ._reconfigure import reconfigure as reconfigure
    from ._reference_models import KeplerReference as KeplerReference
    from ._reference_models import SchweighartSedwickParams as SchweighartSedwickParams
    from ._reference_models import hcw_field as hcw_field
    from ._reference_models import hcw_matrix as hcw_matrix
    from ._reference_models import hcw_stm as hcw_stm
    from ._reference_models import kepler_reference as kepler_reference
    from ._reference_models import schweighart_sedwick_constants as schweighart_sedwick_constants
    from ._reference_models import schweighart_sedwick_field as schweighart_sedwick_field
    from ._reference_models import schweighart_sedwick_matrix as schweighart_sedwick_matrix
    from ._reference_models import schweighart_sedwick_params as schweighart_sedwick_params
    from ._reference_models import schweighart_sedwick_solution as schweighart_sedwick_solution
    from ._reference_models import schweighart_sedwick_stm as schweighart_sedwick_stm
    from ._reference_models import tschauner_hempel_field as tschauner_hempel_field
    from ._reference_models import yamanaka_ankersen_stm as yamanaka_ankersen_stm
    from ._relative import eci_from_relative as eci_from_relative
    from ._relative import lvlh_angular_velocity as lvlh_angular_velocity
    from ._relative import relative_from_eci as relative_from_eci
    from ._sensitivity import StateTransition as StateTransition
    from ._sensitivity import StateTransitionTensors as StateTransitionTensors
    from ._sensitivity import body_sensitivity as body_sensitivity
    from ._sensitivity import state_transition_tensors as state_transition_tensors
    from ._sensitivity import stm as stm
    from ._sensitivity import trajectory_value_and_grad as trajectory_value_and_grad
    from ._solver import FormationDopri8 as FormationDopri8
    from ._solver import SolverOptions as SolverOptions
    from ._validate import LowPrecisionWarning as LowPrecisionWarning


def _public_names() -> dict[str, str]:
    """name -> private module, read from the TYPE_CHECKING block of this file."""
    tree = _ast.parse(_pathlib.Path(__file__).read_text(encoding="utf-8"))
    table = {}
    for node in tree.body:
        if isinstance(node, _ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                for alias in imp.names:
                    table[alias.asname or alias.name] = imp.module
    return table


_LAZY = _public_names()
__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'formation_jax' has no attribute {name!r}")
    value = getattr(_importlib.import_module("." + module, __name__), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

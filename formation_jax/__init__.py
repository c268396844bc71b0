"""formation_jax: satellite formation flying under J2, in JAX."""

from ._body import EARTH as EARTH, Body as Body
from ._design import (
    DesignResult as DesignResult,
    GeometryError as GeometryError,
    bounded_pco as bounded_pco,
    design_bounded as design_bounded,
)
from ._drift import (
    Drift as Drift,
    FittedGeometry as FittedGeometry,
    drift as drift,
    trajectory_drift as trajectory_drift,
)
from ._dynamics import (
    FormationState as FormationState,
    LeaderTerms as LeaderTerms,
    follower_derivative as follower_derivative,
    follower_field as follower_field,
    formation_field as formation_field,
    leader_derivative as leader_derivative,
    leader_field as leader_field,
    leader_terms as leader_terms,
)
from ._elements import (
    eci_to_elements as eci_to_elements,
    elements_to_eci as elements_to_eci,
    leader_elements as leader_elements,
    leader_from_elements as leader_from_elements,
)
from ._frames import (
    eci_from_leader as eci_from_leader,
    leader_from_eci as leader_from_eci,
    lvlh_to_eci_matrix as lvlh_to_eci_matrix,
)
from ._fidelity import (
    FidelityStudy as FidelityStudy,
    ModelFidelity as ModelFidelity,
    fidelity_study as fidelity_study,
    predict_relative as predict_relative,
)
from ._geometry import (
    RelativeOrbit as RelativeOrbit,
    along_track as along_track,
    evenly_phased_pco as evenly_phased_pco,
    formation as formation,
    gco as gco,
    in_plane_ellipse as in_plane_ellipse,
    pco as pco,
)
from ._initial_conditions import (
    hcw_initial_conditions as hcw_initial_conditions,
    initial_conditions as initial_conditions,
    j2_invariant_conditions as j2_invariant_conditions,
    j2_invariant_delta_a_circular as j2_invariant_delta_a_circular,
    mean_element_initial_conditions as mean_element_initial_conditions,
    ss_initial_conditions as ss_initial_conditions,
)
from ._invariants import (
    orbital_energy as orbital_energy,
    polar_angular_momentum as polar_angular_momentum,
)
from ._linear import (
    LinearSTM as LinearSTM,
    linear_field as linear_field,
    linear_stm as linear_stm,
    system_matrix as system_matrix,
)
from ._mean_elements import (
    j2_secular_rates as j2_secular_rates,
    mean_to_osculating as mean_to_osculating,
    mean_to_true_anomaly as mean_to_true_anomaly,
    osculating_to_mean as osculating_to_mean,
    true_to_mean_anomaly as true_to_mean_anomaly,
)
from ._propagate import Trajectory as Trajectory, propagate as propagate
from ._reference_models import (
    KeplerReference as KeplerReference,
    SchweighartSedwickParams as SchweighartSedwickParams,
    hcw_field as hcw_field,
    hcw_matrix as hcw_matrix,
    hcw_stm as hcw_stm,
    kepler_reference as kepler_reference,
    schweighart_sedwick_constants as schweighart_sedwick_constants,
    schweighart_sedwick_field as schweighart_sedwick_field,
    schweighart_sedwick_matrix as schweighart_sedwick_matrix,
    schweighart_sedwick_params as schweighart_sedwick_params,
    schweighart_sedwick_solution as schweighart_sedwick_solution,
    schweighart_sedwick_stm as schweighart_sedwick_stm,
    tschauner_hempel_field as tschauner_hempel_field,
    yamanaka_ankersen_stm as yamanaka_ankersen_stm,
)
from ._relative import (
    eci_from_relative as eci_from_relative,
    lvlh_angular_velocity as lvlh_angular_velocity,
    relative_from_eci as relative_from_eci,
)
from ._validate import LowPrecisionWarning as LowPrecisionWarning

__version__ = "0.1.0"

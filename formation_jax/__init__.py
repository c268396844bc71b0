"""formation_jax: satellite formation flying under J2, in JAX."""

from ._body import EARTH as EARTH, Body as Body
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
from ._invariants import (
    orbital_energy as orbital_energy,
    polar_angular_momentum as polar_angular_momentum,
)
from ._propagate import Trajectory as Trajectory, propagate as propagate
from ._relative import (
    eci_from_relative as eci_from_relative,
    lvlh_angular_velocity as lvlh_angular_velocity,
    relative_from_eci as relative_from_eci,
)
from ._validate import LowPrecisionWarning as LowPrecisionWarning

__version__ = "0.1.0"

"""Delta-v-optimal reconfiguration between PCOs, verified in the ECI truth with the
same thrust, and compared with the impulsive HCW lower bound."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import formation_jax as fj

M = 1e-3  # km


@pytest.fixture(scope="module")
def manoeuvre():
    leader0 = fj.leader_from_elements(ref.RE + 500.0, 1e-3, np.radians(50.0), 0.3, 0.5, 0.1)
    n = float(fj.leader_mean_motion(leader0))
    period = 2 * np.pi / n
    # Start and target orbits from the J2-invariant mean-element initial conditions.
    x1 = fj.mean_element_initial_conditions(leader0, fj.pco(1.0, 0.0))
    x2 = fj.mean_element_initial_conditions(leader0, fj.pco(2.0, np.pi / 2))
    res = fj.reconfigure(leader0, x1, x2, 3 * period, 60, n_steps=2000)
    return leader0, x1, x2, res


def test_terminal_state_in_the_eci_truth_is_on_the_target_orbit(manoeuvre):
    leader0, x1, x2, res = manoeuvre
    r_l, v_l = (np.asarray(a) for a in fj.eci_from_leader(leader0))
    r1, v1 = (np.asarray(a) for a in fj.eci_from_relative(leader0, x1))
    r2, v2 = (np.asarray(a) for a in fj.eci_from_relative(leader0, x2))
    grid, thrust = np.asarray(res.times), np.asarray(res.thrust)

    def fa(t, r, v, rl, vl):
        i = min(max(np.searchsorted(grid, t, side="right") - 1, 0), len(thrust) - 1)
        return ref.lvlh_to_eci_vector(rl, vl, thrust[i])

    ts = grid[[0, -1]]
    moved = ref.perturbed_relative_truth(r_l, v_l, r1[None], v1[None], ts, None, [fa],
                                         breaks=grid)[-1, 0]
    target = ref.perturbed_relative_truth(r_l, v_l, r2[None], v2[None], ts, None,
                                          [None])[-1, 0]
    n = float(fj.leader_mean_motion(leader0))
    assert np.linalg.norm(moved[:3] - target[:3]) < 1 * M
    assert np.linalg.norm(moved[3:] - target[3:]) < 1 * M * n
    # Without the thrust the follower is a kilometre-scale distance away.
    coast = ref.perturbed_relative_truth(r_l, v_l, r1[None], v1[None], ts, None, [None])[-1, 0]
    assert np.linalg.norm(coast[:3] - target[:3]) > 0.5


def test_delta_v_is_near_the_impulsive_lower_bound(manoeuvre):
    leader0, _, _, res = manoeuvre
    lb = float(fj.pco_delta_v_lower_bound(leader0, 1.0, 0.0, 2.0, np.pi / 2))
    dv = float(res.delta_v)
    # The bound holds for any thrust (impulsive, HCW); J2 and the along-track centre
    # add a little. The optimizer finds burns within 15 % of it.
    assert lb * 0.98 < dv < 1.15 * lb
    # Reported delta-v is the thrust's: sum |u_k| dt_k.
    dt = np.diff(np.asarray(res.times))
    np.testing.assert_allclose(dv, np.sum(np.linalg.norm(np.asarray(res.thrust), axis=1) * dt))
    # A few burns: most intervals coast.
    mag = np.linalg.norm(np.asarray(res.thrust), axis=1)
    assert np.mean(mag < 0.05 * mag.max()) > 0.6


def test_bad_arguments():
    leader0 = fj.leader_from_elements(ref.RE + 500.0, 1e-3, 0.9, 0.3, 0.5, 0.1)
    x = jnp.zeros(6)
    with pytest.raises(ValueError, match="n_segments"):
        fj.reconfigure(leader0, x, x, 100.0, 2)
    with pytest.raises(ValueError, match="duration"):
        fj.reconfigure(leader0, x, x, -1.0, 10)
    with pytest.raises(ValueError, match="rel_target"):
        fj.reconfigure(leader0, x, jnp.zeros(5), 100.0, 10)

"""The package's `diffeqsolve`: diffrax's solve with its step-end threshold traced as
one loop. Checked against equinox's own `prevbefore`, bit for bit, and against
`diffrax.diffeqsolve` on the same problem."""

import diffrax
import diffrax._integrate
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from formation_jax._diffeqsolve import _Internal, diffeqsolve


def _specials(dtype):
    info = np.finfo(dtype)
    rng = np.random.default_rng(3)
    values = [0.0, -0.0, info.tiny, -info.tiny, info.smallest_subnormal,
              -info.smallest_subnormal, info.max, -info.max, np.inf, -np.inf, np.nan,
              1.0, -1.0, 2.0, 0.5, 1024.0, 6.0e4, 86400.0 * 30]
    values += list(rng.normal(0, 1e4, 200)) + list(10.0 ** rng.uniform(-30, 30, 200))
    values += [2.0**k for k in range(-20, 40)]
    return np.asarray(values, dtype)


def _equinox_chain(x, k):
    for _ in range(k):
        x = eqxi.prevbefore(x)
    return x


def _bits(x):
    return np.atleast_1d(np.asarray(x)).view(np.uint8)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("length", [1, 100, 300])
def test_the_chain_diffrax_calls_equals_equinox(dtype, length):
    # diffrax's loop: 100 calls, each on the last one's result. 300 spans three of the
    # loops the results are read from; the values include zeros, subnormal numbers,
    # infinities and NaN.
    x = jnp.asarray(_specials(dtype))

    def chain(x):
        internal = _Internal()
        for _ in range(length):
            x = internal.prevbefore(x)
        return x

    ours = jax.jit(chain)(x)
    assert ours.dtype == x.dtype
    theirs = jax.jit(lambda x: _equinox_chain(x, length))(x)
    np.testing.assert_array_equal(_bits(ours), _bits(theirs))


def test_a_call_on_another_value_starts_a_new_chain():
    internal = _Internal()
    a = internal.prevbefore(internal.prevbefore(jnp.asarray(1.0)))
    b = internal.prevbefore(jnp.asarray(8.0))
    np.testing.assert_array_equal(_bits(a), _bits(_equinox_chain(jnp.asarray(1.0), 2)))
    np.testing.assert_array_equal(_bits(b), _bits(_equinox_chain(jnp.asarray(8.0), 1)))


def test_a_chain_passes_tangents_as_equinox():
    def chain(x):
        internal = _Internal()
        for _ in range(3):
            x = internal.prevbefore(x)
        return x

    x = jnp.asarray([3.0, -2.0, 0.0])
    _, tangent = jax.jvp(chain, (x,), (jnp.asarray([1.0, 2.0, 3.0]),))
    np.testing.assert_array_equal(tangent, [1.0, 2.0, 3.0])


def _solve(solve, t1):
    # A harmonic oscillator whose end time varies (traced), with outputs at t1.
    return solve(diffrax.ODETerm(lambda t, y, args: jnp.stack([y[1], -y[0]])), diffrax.Dopri5(),
                 t0=0.0, t1=t1, dt0=None, y0=jnp.asarray([1.0, 0.0]),
                 saveat=diffrax.SaveAt(ts=jnp.linspace(0.0, t1, 7)),
                 stepsize_controller=diffrax.PIDController(rtol=1e-9, atol=1e-12))


def test_same_solution_and_a_smaller_program_than_diffrax():
    t1 = jnp.asarray(10.0)
    ours = jax.jit(lambda t1: _solve(diffeqsolve, t1))
    theirs = jax.jit(lambda t1: _solve(diffrax.diffeqsolve, t1))
    a, b = ours(t1), theirs(t1)
    np.testing.assert_array_equal(a.ys, b.ys)
    np.testing.assert_array_equal(a.ts, b.ts)
    assert int(a.stats["num_steps"]) == int(b.stats["num_steps"])
    # The threshold's chain of next_after operations is gone from the program (one is
    # left, in the body of the loop the results are read from), and only while the
    # package's call traced: diffrax's own module is as it was.
    assert ours.lower(t1).as_text().count("next_after") <= 2
    assert theirs.lower(t1).as_text().count("next_after") >= 100
    assert diffrax._integrate.eqxi is eqxi


def test_module_is_restored_when_the_solve_fails():
    with pytest.raises(TypeError):
        diffeqsolve(diffrax.ODETerm(lambda t, y, args: y), diffrax.Dopri5(), t0=0.0, t1=1.0,
                    dt0=None, y0="not an array")
    assert diffrax._integrate.eqxi is eqxi

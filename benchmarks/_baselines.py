"""Shared pieces of the benchmarks: the formation task, its truth, and the same task done
with scipy and with heyoka on ECI states.

The baselines do what a user without formation_jax would do: integrate the Cartesian J2
equations of every satellite (leader and each follower) in ECI, then difference the
states into the leader's LVLH frame. Nothing here imports formation_jax, so the
benchmarks may compare its output with these.

Units: km, s, rad. Arrays of satellites are `(M, 3)`; trajectories `(T, M, 3)`.
"""

import copy
import math
import multiprocessing as mp
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _requirements import require_extra  # noqa: E402

# Every benchmark that imports this module compares against scipy and heyoka.
require_extra("bench", Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "this benchmark")

from scipy.integrate import solve_ivp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import reference as ref  # noqa: E402  (tests/reference.py: plain numpy/scipy truth)

MU, RE, J2 = ref.MU, ref.RE, ref.J2


@dataclass(frozen=True)
class Formation:
    """A leader and `n` followers, as ECI states at `ts[0]`, and the output times."""

    r_l: np.ndarray  # (3,) km
    v_l: np.ndarray  # (3,) km/s
    r_f: np.ndarray  # (n, 3) km
    v_f: np.ndarray  # (n, 3) km/s
    ts: np.ndarray  # (T,) s
    period: float  # Keplerian period of the leader, s

    @property
    def n(self) -> int:
        return len(self.r_f)

    def take(self, idx) -> "Formation":
        """The same leader with the followers `idx` only."""
        idx = np.asarray(idx)
        return Formation(self.r_l, self.v_l, self.r_f[idx], self.v_f[idx], self.ts, self.period)


def leo_formation(
    n: int,
    *,
    altitude: float = 700.0,
    ecc: float = 1e-3,
    inc_deg: float = 45.0,
    orbits: float = 10.0,
    outputs_per_orbit: int = 1,
    separation: tuple[float, float] = (0.1, 10.0),
    seed: int = 0,
) -> Formation:
    """A near-circular LEO leader and `n` followers at separations log-uniform in
    `separation` (km).

    Each follower has the leader's semi-major axis (so no first-order along-track drift)
    and small offsets in e, i, raan, argp and true anomaly, in a random direction, scaled
    so that the follower sits about `s` km from the leader. Follower k is the same for
    every n >= k + 1, so that results at different n share followers.
    """
    a = RE + altitude
    inc = math.radians(inc_deg)
    raan, argp, nu = 0.3, 0.5, 0.1
    # Separate streams so that the first k followers do not depend on n.
    s = np.exp(np.random.default_rng([seed, 0]).uniform(*np.log(separation), size=n))
    u = np.random.default_rng([seed, 1]).normal(size=(n, 5))
    d = u / np.linalg.norm(u, axis=1, keepdims=True) * (s / a)[:, None]
    r_l, v_l = ref.kepler_to_eci(a, ecc, inc, raan, argp, nu)

    def follower(dk):
        return ref.kepler_to_eci(a, ecc + dk[0], inc + dk[1], raan + dk[2] / math.sin(inc),
                                 argp + dk[3], nu + dk[4])

    r_f = np.empty((n, 3))
    v_f = np.empty((n, 3))
    for k in range(n):
        # Offsets this small act linearly: one rescale puts the follower at exactly s_k.
        dk = d[k] * s[k] / np.linalg.norm(follower(d[k])[0] - r_l)
        r_f[k], v_f[k] = follower(dk)
    period = 2 * math.pi * math.sqrt(a**3 / MU)
    ts = np.linspace(0.0, orbits * period, int(round(orbits * outputs_per_orbit)) + 1)
    return Formation(r_l, v_l, r_f, v_f, ts, period)


def lvlh(r_l, v_l, r_f, v_f):
    """LVLH relative states `(T, M, 6)` from leader `(T, 3)` and followers `(T, M, 3)`."""
    return ref.relative_lvlh(r_l[:, None], v_l[:, None], r_f, v_f)


def truth(form: Formation, rtol: float = 3e-14):
    """LVLH relative states `(T, n, 6)` of every follower of `form` from DOP853 on the
    leader and each follower's ECI offset (tests/reference.py). On the LEO scenario it
    agrees with heyoka in 80-bit long double to 0.001 mm over 10 orbits."""
    r_l, v_l, r_f, v_f = ref.propagate_formation_eci(
        form.r_l, form.v_l, form.r_f, form.v_f, form.ts, rtol=rtol
    )
    return lvlh(r_l, v_l, r_f, v_f)


def position_error_mm(rel, rel_true) -> float:
    """Largest relative-position error over times and followers, mm."""
    return float(np.max(np.linalg.norm(rel[..., :3] - rel_true[..., :3], axis=-1)) * 1e6)


# --- scipy -----------------------------------------------------------------------------

_K = 1.5 * J2 * MU * RE**2


def _j2_rhs(t, s):
    # Scalar math: for a 6-vector this is several times faster than numpy array ops,
    # which is what a careful scipy user would write.
    x, y, z, vx, vy, vz = s
    r2 = x * x + y * y + z * z
    r = math.sqrt(r2)
    mu_r3 = MU / (r2 * r)
    f = _K / (r2 * r2 * r)
    zz = 5.0 * z * z / r2
    return np.array([vx, vy, vz, -x * (mu_r3 + f * (1 - zz)), -y * (mu_r3 + f * (1 - zz)),
                     -z * (mu_r3 + f * (3 - zz))])


def scipy_propagate(r0, v0, ts, rtol: float, atol: float):
    """solve_ivp DOP853 on each satellite's ECI state in turn, output at `ts`.

    **Returns:** `r, v` `(T, M, 3)` and the steps of each satellite `(M,)`, counted as
    function evaluations / 12 (DOP853's evaluations per step).
    """
    r0, v0 = np.atleast_2d(r0), np.atleast_2d(v0)
    out = np.empty((len(ts), len(r0), 6))
    steps = np.empty(len(r0))
    for m, (r, v) in enumerate(zip(r0, v0, strict=True)):
        sol = solve_ivp(_j2_rhs, (ts[0], ts[-1]), np.concatenate([r, v]), method="DOP853",
                        t_eval=ts, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"scipy DOP853 failed on satellite {m}: {sol.message}")
        out[:, m] = sol.y.T
        steps[m] = sol.nfev / 12
    return out[..., :3], out[..., 3:], steps


def scipy_formation(form: Formation, rtol: float, atol: float | None = None):
    """The task with scipy: leader and followers separately, then LVLH.

    `atol` defaults to `1e-3 * rtol` (km, km/s): with |r| ~ 7000 km the relative
    tolerance sets the step. Returns relative states `(T, n, 6)` and steps `(n + 1,)`.
    """
    atol = 1e-3 * rtol if atol is None else atol
    r, v, steps = scipy_propagate(np.vstack([form.r_l, form.r_f]),
                                  np.vstack([form.v_l, form.v_f]), form.ts, rtol, atol)
    return lvlh(r[:, 0], v[:, 0], r[:, 1:], v[:, 1:]), steps


# --- heyoka ----------------------------------------------------------------------------

def heyoka_j2_equations():
    """Cartesian two-body + J2 equations of one satellite, as heyoka expressions."""
    import heyoka as hy

    x, y, z, vx, vy, vz = hy.make_vars("x", "y", "z", "vx", "vy", "vz")
    r2 = x * x + y * y + z * z
    r = hy.sqrt(r2)
    mu_r3 = MU / (r2 * r)
    f = _K / (r2 * r2 * r)
    zz = 5.0 * z * z / r2
    return [(x, vx), (y, vy), (z, vz),
            (vx, -x * (mu_r3 + f * (1.0 - zz))),
            (vy, -y * (mu_r3 + f * (1.0 - zz))),
            (vz, -z * (mu_r3 + f * (3.0 - zz)))]


class HeyokaBatch:
    """heyoka's batch-mode Taylor integrator for the J2 equations: `batch_size`
    satellites advance together in SIMD lanes, each with its own step size.

    Building it JIT-compiles the integrator with LLVM; `compile_s` is that time, measured
    with heyoka's in-memory and on-disk caches disabled, so it is a cold compile.
    `threads` integrators (copies) split the batches between threads.
    """

    def __init__(self, tol: float, batch_size: int | None = None, threads: int = 1):
        import heyoka as hy

        hy.llvm_state.set_diskcache_enabled(False)
        hy.llvm_state.clear_memcache()
        self.batch_size = batch_size or hy.recommended_simd_size()
        self.threads = threads
        self.tol = tol
        start = time.perf_counter()
        ta = hy.taylor_adaptive_batch(heyoka_j2_equations(), np.zeros((6, self.batch_size)),
                                      tol=tol)
        self._integrators = [ta] + [copy.deepcopy(ta) for _ in range(threads - 1)]
        self.compile_s = time.perf_counter() - start
        self.order = ta.order

    def propagate(self, r0, v0, ts):
        """ECI states of `M` satellites at `ts`: `r, v` `(T, M, 3)`, steps `(M,)`."""
        states = np.concatenate([np.atleast_2d(r0), np.atleast_2d(v0)], axis=1)
        m, b, t = len(states), self.batch_size, len(ts)
        nb = -(-m // b)
        # Pad the last batch with copies of the last satellite.
        padded = np.concatenate([states, np.repeat(states[-1:], nb * b - m, axis=0)])
        blocks = padded.reshape(nb, b, 6)
        grid = np.repeat(ts, b).reshape(t, b)
        out = np.empty((nb, t, 6, b))
        steps = np.empty((nb, b))

        def work(ta, block_ids):
            for k in block_ids:
                ta.set_time(float(ts[0]))
                ta.state[:] = blocks[k].T
                _, out[k] = ta.propagate_grid(grid)
                steps[k] = [res[3] for res in ta.propagate_res]

        if self.threads == 1:
            work(self._integrators[0], range(nb))
        else:
            with ThreadPoolExecutor(self.threads) as pool:
                list(pool.map(work, self._integrators,
                              [range(i, nb, self.threads) for i in range(self.threads)]))
        y = out.transpose(1, 0, 3, 2).reshape(t, nb * b, 6)[:, :m]
        return y[..., :3], y[..., 3:], steps.reshape(-1)[:m]

    def formation(self, form: Formation):
        """The task with heyoka: relative states `(T, n, 6)` and steps `(n + 1,)`."""
        r, v, steps = self.propagate(np.vstack([form.r_l, form.r_f]),
                                     np.vstack([form.v_l, form.v_f]), form.ts)
        return lvlh(r[:, 0], v[:, 0], r[:, 1:], v[:, 1:]), steps


def _shared(name_or_size, shape, create=False):
    """A numpy view on a shared-memory block, and the block (keep it alive)."""
    if create:
        shm = shared_memory.SharedMemory(create=True, size=max(1, name_or_size))
    else:
        shm = shared_memory.SharedMemory(name=name_or_size)
    return np.ndarray(shape, np.float64, buffer=shm.buf), shm


def _heyoka_worker(conn, start, done, command, cpu, rank, tol, batch_size):
    """One worker of `HeyokaProcesses`: build (JIT-compile) an integrator, then serve
    each formation the parent loads, until it sends None."""
    hb = HeyokaBatch(tol, batch_size)
    conn.send((hb.compile_s, hb.order, hb.batch_size))
    while (msg := conn.recv()) is not None:
        _serve_formation(hb, msg, conn, start, done, command, cpu, rank)


def _integrate_share(hb, states, out, steps, lo, hi, ts):
    if hi > lo:
        r, v, s = hb.propagate(states[lo:hi, :3], states[lo:hi, 3:], ts)
        out[:, lo:hi, :3], out[:, lo:hi, 3:], steps[lo:hi] = r, v, s


def _serve_formation(hb, msg, conn, start, done, command, cpu, rank):
    """Integrate satellites [lo, hi) of the loaded formation once (untimed), then again
    each time the barrier `start` releases this worker with `command` 1, writing the
    ECI states into shared memory and meeting the parent at `done`; return on 0."""
    names, m, ts, lo, hi = msg
    states, shm_in = _shared(names[0], (m, 6))
    out, shm_out = _shared(names[1], (len(ts), m, 6))
    steps, shm_steps = _shared(names[2], (m,))

    share = (hb, states, out, steps, lo, hi, ts)
    _integrate_share(*share)  # untimed: first use of this shape
    conn.send("loaded")
    while True:
        start.wait()
        if command.value == 0:
            break
        c0 = time.process_time()
        _integrate_share(*share)
        cpu[rank] = time.process_time() - c0
        done.wait()
    del share, states, out, steps  # views on the blocks: drop them before close
    for shm in (shm_in, shm_out, shm_steps):
        shm.close()
    conn.send("unloaded")


class HeyokaProcesses:
    """heyoka's batch integrator in `procs` worker processes (spawned), each owning one
    integrator and a contiguous share of the satellites (whole SIMD batches).

    The constructor starts the workers and waits until each has JIT-compiled its
    integrator; `load(form)` puts the formation's ECI states in shared memory and has
    each worker integrate its share once, untimed. `formation()` is the part to time:
    it releases the waiting workers on a barrier, waits for all of them on a second
    one and differences the states (written by the workers into shared memory) into
    LVLH. Process start-up and compilation are thus outside it; handing the work out
    and collecting it are inside. Use as a context manager (or call `close`).
    """

    def __init__(self, tol: float, batch_size: int | None = None, procs: int = 2,
                 timeout: float = 600.0):
        ctx = mp.get_context("spawn")
        self.procs = procs
        self._start = ctx.Barrier(procs + 1, timeout=timeout)
        self._done = ctx.Barrier(procs + 1, timeout=timeout)
        self._command = ctx.Value("i", 1, lock=False)
        self._cpu = ctx.Array("d", procs, lock=False)
        self._conns, self._workers = [], []
        start = time.perf_counter()
        for rank in range(procs):
            parent, child = ctx.Pipe()
            w = ctx.Process(target=_heyoka_worker, daemon=True,
                            args=(child, self._start, self._done, self._command, self._cpu,
                                  rank, tol, batch_size))
            w.start()
            self._conns.append(parent)
            self._workers.append(w)
        info = [c.recv() for c in self._conns]
        # Start-up (spawn, imports) and compile together; the compile alone is in info.
        self.startup_s = time.perf_counter() - start
        self.compile_s = max(i[0] for i in info)
        self.order, self.batch_size = info[0][1], info[0][2]
        self.tol = tol
        self._form = None
        self._shm = []

    def load(self, form: Formation):
        """Hand `form` to the workers and run it once on each (untimed)."""
        self._unload()
        m, t, b = form.n + 1, len(form.ts), self.batch_size
        states, shm_in = _shared(m * 6 * 8, (m, 6), create=True)
        out, shm_out = _shared(t * m * 6 * 8, (t, m, 6), create=True)
        steps, shm_steps = _shared(m * 8, (m,), create=True)
        states[:, :3] = np.vstack([form.r_l, form.r_f])
        states[:, 3:] = np.vstack([form.v_l, form.v_f])
        self._shm = [shm_in, shm_out, shm_steps]
        self._out, self._steps = out, steps
        # Whole batches per worker, as even as that allows.
        nb = -(-m // b)
        edges = [min(m, b * (nb * k // self.procs)) for k in range(self.procs + 1)]
        names = tuple(s.name for s in self._shm)
        for k, c in enumerate(self._conns):
            c.send((names, m, np.asarray(form.ts, np.float64), edges[k], edges[k + 1]))
        for c in self._conns:
            if c.recv() != "loaded":
                raise RuntimeError("a heyoka worker failed to load the formation")
        self._form = form
        self._command.value = 1

    def formation(self):
        """The task on the loaded formation: relative states `(T, n, 6)` and steps
        `(n + 1,)`, as `HeyokaBatch.formation`."""
        self._start.wait()
        self._done.wait()
        y = self._out
        return lvlh(y[:, 0, :3], y[:, 0, 3:], y[:, 1:, :3], y[:, 1:, 3:]), self._steps.copy()

    def worker_cpu_s(self) -> float:
        """CPU time of the workers in the last `formation()` call, summed."""
        return float(sum(self._cpu))

    def _unload(self):
        if self._form is None:
            return
        self._command.value = 0
        self._start.wait()
        for c in self._conns:
            c.recv()
        del self._out, self._steps
        for shm in self._shm:
            shm.close()
            shm.unlink()
        self._shm, self._form = [], None

    def close(self):
        self._unload()
        for c in self._conns:
            c.send(None)
        for w in self._workers:
            w.join(timeout=10)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- tolerance calibration --------------------------------------------------------------

def loosest_tolerance(error_of, ladder, target_mm: float):
    """Walk `ladder` from loose to tight and return `(tol, error_mm, tried)` for the
    first tolerance whose error `error_of(tol)` (mm) is within `target_mm`; `tried` lists
    `(tol, error_mm)` for every tolerance evaluated."""
    tried = []
    for tol in ladder:
        err = error_of(tol)
        tried.append((tol, err))
        if err <= target_mm:
            return tol, err, tried
    raise RuntimeError(f"no tolerance in {ladder} reached {target_mm} mm: {tried}")

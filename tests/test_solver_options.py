"""SolverOptions: one options object for every entry point that solves, the rule that a
keyword given beside `options=` replaces that field, its checks, and an import graph
without cycles (the solver module sits below everything that solves)."""

import ast
import importlib
import pathlib

import diffrax
import jax
import numpy as np
import pytest

import formation_jax as fj
from formation_jax import _solver

PACKAGE = pathlib.Path(fj.__file__).resolve().parent

LEADER0 = np.asarray(fj.leader_from_elements(7000.0, 1e-3, 0.9, 0.1, 0.2, 0.3))
REL0 = np.array([[0.1, 0.2, 0.3, 1e-4, -2e-4, 1e-5], [1.0, 0.0, 0.0, 0.0, -2.1e-3, 0.0]])
TS = np.linspace(0.0, 3000.0, 4)
COV = np.diag([1e-6] * 3 + [1e-12] * 3)


def _same_trajectory(a, b):
    for name in ("ts", "leader", "relative", "num_steps", "result", "surface_time",
                 "leader_surface_time"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert x.shape == y.shape and np.array_equal(x, y), name


# --------------------------------------------------------------------------- defaults


def test_defaults_are_propagates_defaults():
    o = fj.SolverOptions()
    # rtol and atol not given: propagate then targets its default accuracy (1 mm); the
    # solves without targets use the fixed defaults.
    assert (o.rtol, o.atol, o.max_steps) == (None, None, 1_000_000)
    o = o.fixed_tolerances()
    assert (o.rtol, o.atol) == (1e-11, 1e-12)
    assert (o.accuracy, o.solver, o.dt0, o.progress_meter) == (None, None, None, None)
    assert o.adjoint == "reverse" and o.step_to_outputs is True
    fj.propagate  # noqa: B018  (imports the module, as the benchmarks do)
    assert fj._propagate.DEFAULT_RTOL == o.rtol and fj._propagate.DEFAULT_ATOL == o.atol
    assert fj._propagate.DEFAULT_MAX_STEPS == o.max_steps
    assert isinstance(o.diffrax_solver(), diffrax.Dopri8)
    assert isinstance(o.diffrax_adjoint(), diffrax.RecursiveCheckpointAdjoint)
    assert isinstance(o.replace(adjoint="forward").diffrax_adjoint(), diffrax.ForwardMode)


def test_replace_and_equality():
    o = fj.SolverOptions(rtol=1e-9, max_steps=5000)
    p = o.replace(atol=1e-10)
    assert (p.rtol, p.atol, p.max_steps) == (1e-9, 1e-10, 5000)
    assert o.atol is None  # frozen: replace returns a copy
    assert p == fj.SolverOptions(rtol=1e-9, atol=1e-10, max_steps=5000)
    assert hash(p) == hash(fj.SolverOptions(rtol=1e-9, atol=1e-10, max_steps=5000))
    with pytest.raises(AttributeError):
        o.rtol = 1e-3
    with pytest.raises(TypeError, match=r"no field 'tolerance'"):
        o.replace(tolerance=1e-3)
    with pytest.raises(ValueError, match=r"^rtol must satisfy 0 < rtol < 1, got 2$"):
        o.replace(rtol=2.0)


# --------------------------------------------------------------------------- checks


@pytest.mark.parametrize(
    "name,value,match",
    [
        ("rtol", 0.0, r"^rtol must satisfy 0 < rtol < 1, got 0$"),
        ("rtol", "tight", r"^rtol must be a real number, got 'tight'"),
        ("atol", -1e-12, r"^atol must be a finite number >= 0 km, got -1e-12"),
        ("accuracy", 0.0, r"^accuracy must be a finite number > 0 km, got 0"),
        ("accuracy", np.nan, r"^accuracy must be a finite number > 0 km, got nan"),
        ("solver", "dopri8", r"^solver must be None or a diffrax.AbstractSolver, got 'dopri8'"),
        ("max_steps", 0, r"^max_steps must be a positive integer, got 0"),
        ("max_steps", None, r"^max_steps must be a positive integer, got None"),
        ("dt0", -10.0, r"^dt0 must be None or a finite number > 0 s, got -10"),
        ("adjoint", "backward", r"^adjoint must be 'reverse', 'forward' or a diffrax"),
        ("step_to_outputs", "yes", r"^step_to_outputs must be True or False, got 'yes'"),
        ("progress_meter", "tqdm", r"^progress_meter must be None or a diffrax.Abstract"),
    ],
)
def test_bad_field_names_itself(name, value, match):
    with pytest.raises(ValueError, match=match):
        fj.SolverOptions(**{name: value})


def test_options_must_be_solver_options():
    with pytest.raises(ValueError, match=r"^options must be None or a SolverOptions, got"):
        fj.propagate(LEADER0, REL0, TS, options={"rtol": 1e-9})


def test_bad_keyword_beside_good_options_names_the_keyword():
    with pytest.raises(ValueError, match=r"^dt0 must be None or a finite number > 0 s"):
        fj.propagate(LEADER0, REL0, TS, options=fj.SolverOptions(rtol=1e-9), dt0=0.0)


# --------------------------------------------------------------------------- results


@pytest.mark.parametrize("model", ["nonlinear", "linear"])
def test_options_give_the_keywords_result_bit_for_bit(model):
    kw = dict(rtol=1e-9, atol=1e-10, max_steps=20_000, dt0=30.0, step_to_outputs=False,
              solver=diffrax.Dopri8())
    by_keywords = fj.propagate(LEADER0, REL0, TS, model=model, **kw)
    by_options = fj.propagate(LEADER0, REL0, TS, model=model, options=fj.SolverOptions(**kw))
    _same_trajectory(by_keywords, by_options)


def test_given_keyword_replaces_the_field():
    loose = fj.SolverOptions(rtol=1e-6, atol=1e-7, max_steps=20_000)
    tight = fj.propagate(LEADER0, REL0, TS, rtol=1e-10, atol=1e-7, max_steps=20_000)
    overridden = fj.propagate(LEADER0, REL0, TS, options=loose, rtol=1e-10)
    _same_trajectory(tight, overridden)
    # ...and the options themselves are used: the loose solve takes fewer steps.
    plain = fj.propagate(LEADER0, REL0, TS, options=loose)
    assert int(plain.num_steps) < int(tight.num_steps)


# ------------------------------------------------- every entry point passes them through


class _Stop(Exception):
    pass


def _sensitivity_module():
    return importlib.import_module("formation_jax._sensitivity")


def _recorder(seen):
    """Stands in for `propagate`: records the options it would run with, then stops."""

    def fake(*args, options=None, **kw):
        fields = {k: kw.pop(k) for k in list(kw) if k in _FIELDS}
        seen.append(_solver.solver_options(options, **fields))
        raise _Stop

    return fake


_FIELDS = ("rtol", "atol", "solver", "max_steps", "dt0", "adjoint", "progress_meter",
           "step_to_outputs")


def _entry_points():
    # Odd values: a trace cached by another test with the same static options would
    # skip the recorder.
    return {
        "stm": ("_sensitivity", lambda **o: fj.stm(LEADER0, REL0, TS, **o)),
        "body_sensitivity": ("_sensitivity",
                             lambda **o: fj.body_sensitivity(LEADER0, REL0, TS, **o)),
        "state_transition_tensors": (
            "_sensitivity", lambda **o: fj.state_transition_tensors(LEADER0, REL0, TS, **o)),
        "trajectory_value_and_grad": (
            "_sensitivity", lambda **o: fj.trajectory_value_and_grad(
                lambda t: t.relative.sum(), LEADER0, REL0, TS, **o)),
        "predict_covariance": (
            "_sensitivity", lambda **o: fj.predict_covariance(LEADER0, REL0, TS, rel_cov=COV,
                                                              **o)),
        "monte_carlo": ("_montecarlo", lambda **o: fj.monte_carlo(
            LEADER0, REL0, TS, jax.random.key(0), 2, rel_cov=COV, progress=False, **o)),
        "design_bounded": ("_design", lambda **o: fj.design_bounded(
            LEADER0, fj.pco(0.5), n_orbits=2, max_iterations=0, **o)),
        "reconfigure": ("_reconfigure", lambda **o: fj.reconfigure(
            LEADER0, REL0[0], REL0[1], 3000.0, 4, **o)),
    }


@pytest.mark.parametrize("name", sorted(_entry_points()))
def test_entry_point_passes_options_and_keyword_overrides(name, monkeypatch):
    module, call = _entry_points()[name]
    seen = []
    if name in ("stm", "predict_covariance"):
        # stm integrates its variational equations itself: its solve is the stand-in.
        def fake(leader0, rel, ts, body, kwargs, wrt_leader):
            seen.append(_solver.SolverOptions(**kwargs))
            raise _Stop

        monkeypatch.setattr(_sensitivity_module(), "_stm", fake)
    elif name == "monte_carlo":
        # A chunk takes the tolerances as arrays and the other options in a dict.
        def fake(*args):
            (rtol, atol), opts = args[8], args[9]
            seen.append(_solver.SolverOptions(
                rtol=float(rtol), atol=float(atol), max_steps=opts["max_steps"],
                dt0=opts["dt0"], solver=opts["solver"]))
            raise _Stop

        monkeypatch.setattr(importlib.import_module("formation_jax._montecarlo"), "_chunk", fake)
    else:
        monkeypatch.setattr(importlib.import_module(f"formation_jax.{module}"), "propagate",
                            _recorder(seen))
    options = fj.SolverOptions(rtol=3.1e-7, atol=2.7e-9, max_steps=12_345, dt0=17.0)
    with pytest.raises(_Stop):
        call(options=options, rtol=4.3e-8)
    got = seen[0]
    assert got.rtol == 4.3e-8  # the keyword
    assert (got.atol, got.max_steps, got.dt0) == (2.7e-9, 12_345, 17.0)  # the options
    seen.clear()
    with pytest.raises(_Stop):
        call(rtol=5.9e-8, atol=1.3e-9)  # keywords alone, as before options existed
    got = seen[0]
    assert (got.rtol, got.atol, got.max_steps, got.dt0) == (5.9e-8, 1.3e-9, 1_000_000, None)


def test_linear_stm_passes_options(monkeypatch):
    seen = []

    def fake(leader0, ts, body, rtol, solver, max_steps, adjoint, throw, meter, dt0, step):
        seen.append((rtol, max_steps, dt0, step, type(adjoint)))
        raise _Stop

    monkeypatch.setattr(importlib.import_module("formation_jax._linear"), "_solve_stm", fake)
    options = fj.SolverOptions(rtol=1e-9, max_steps=777, adjoint="forward")
    with pytest.raises(_Stop):
        fj.linear_stm(LEADER0, TS, options=options, dt0=5.0, step_to_outputs=False)
    assert seen[0] == (1e-9, 777, 5.0, False, diffrax.ForwardMode)


def test_value_and_grad_adjoint_from_options():
    with pytest.raises(ValueError, match=r"reverse mode: options.adjoint"):
        fj.trajectory_value_and_grad(lambda t: t.relative.sum(), LEADER0, REL0, TS,
                                     options=fj.SolverOptions(adjoint="forward"))
    with pytest.raises(ValueError, match=r"give checkpoints or an adjoint in options"):
        fj.trajectory_value_and_grad(
            lambda t: t.relative.sum(), LEADER0, REL0, TS, checkpoints=8,
            options=fj.SolverOptions(adjoint=diffrax.RecursiveCheckpointAdjoint(16)))


# --------------------------------------------------------------------------- imports


def _import_graph():
    """module -> modules it imports from this package, top-level and inside functions."""
    graph = {}
    for path in sorted(PACKAGE.glob("_*.py")):
        if path.name == "__init__.py":  # its imports are TYPE_CHECKING-only (lazy API)
            continue
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1 and node.module:
                    deps.add(node.module.split(".")[0])
                elif node.level == 1:
                    deps.update(a.name for a in node.names)
                elif node.module and node.module.startswith("formation_jax."):
                    deps.add(node.module.split(".")[1])
            elif isinstance(node, ast.Import):
                deps.update(a.name.split(".")[1] for a in node.names
                            if a.name.startswith("formation_jax."))
        graph[path.stem] = deps
    return graph


def _find_cycle(graph):
    state, stack = {}, []

    def visit(u):
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == "open":
                return stack[stack.index(v):] + [v]
            if v not in state:
                found = visit(v)
                if found:
                    return found
        stack.pop()
        state[u] = "done"
        return None

    for u in sorted(graph):
        if u not in state:
            found = visit(u)
            if found:
                return found
    return None


def test_find_cycle_finds_one():
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": set()}) is None


def test_import_graph_has_no_cycle():
    graph = _import_graph()
    assert {"_solver", "_propagate", "_linear", "_cli"} <= set(graph)
    cycle = _find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_solver_module_is_below_every_solving_module():
    graph = _import_graph()
    below, todo = set(), ["_solver"]
    while todo:
        for v in graph[todo.pop()] - below:
            below.add(v)
            todo.append(v)
    assert not below & {"_propagate", "_linear", "_sensitivity", "_covariance",
                        "_montecarlo", "_design"}, below
    assert "_solver" in graph["_propagate"] and "_solver" in graph["_linear"]
    assert "_propagate" not in graph["_linear"]

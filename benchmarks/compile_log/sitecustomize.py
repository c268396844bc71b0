"""Logs JAX's compile events of every Python process that has this folder on its
PYTHONPATH and `FORMATION_JAX_COMPILE_LOG` set to a folder: one JSON line per event
(trace, lowering, XLA compile, persistent-cache hit) with the function's name and the
pytest test running, in `<folder>/<pid>.jsonl`. Made for finding where the test suite's
time goes (pytest-xdist workers, notebook kernels and subprocesses all inherit the
environment):

    mkdir /tmp/clog
    FORMATION_JAX_COMPILE_LOG=/tmp/clog PYTHONPATH=benchmarks/compile_log \\
        python -m pytest -n 2 --nbmake tests notebooks
    python benchmarks/compile_log/report.py /tmp/clog

The listener is registered when JAX's monitoring module is first imported, so a process
that never imports JAX does not import it here either.
"""

import importlib.abc
import importlib.machinery
import json
import os
import sys

_FOLDER = os.environ.get("FORMATION_JAX_COMPILE_LOG")


def _install(monitoring):
    log = open(os.path.join(_FOLDER, f"{os.getpid()}.jsonl"), "a", buffering=1)  # noqa: SIM115
    hit = [False]

    def listener(event, seconds, **kwargs):
        if event == "/jax/compilation_cache/cache_retrieval_time_sec":
            hit[0] = True  # the backend-compile event that follows was a cache load
            return
        if not event.startswith("/jax/core/compile/"):
            return
        record = {"event": event.rsplit("/", 1)[-1], "seconds": seconds,
                  "fun": kwargs.get("fun_name"),
                  "test": os.environ.get("PYTEST_CURRENT_TEST", ""), "cwd": os.getcwd()}
        if event.endswith("backend_compile_duration"):
            record["hit"], hit[0] = hit[0], False
        log.write(json.dumps(record) + "\n")

    monitoring.register_event_duration_secs_listener(listener)


class _AfterMonitoring(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "jax._src.monitoring":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        inner = spec.loader

        class Loader(importlib.abc.Loader):
            def create_module(self, spec):
                return inner.create_module(spec)

            def exec_module(self, module):
                inner.exec_module(module)
                _install(module)

        spec.loader = Loader()
        return spec


if _FOLDER:
    sys.meta_path.insert(0, _AfterMonitoring())

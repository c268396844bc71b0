"""The command line: every user error exits with status 2 and one line naming the flag,
before anything is imported or computed; plots only when asked; `--help` is fast."""

import os
import subprocess
import sys
import time

import pytest

from formation_jax._cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(*args, env=None, timeout=600):
    """`formation-jax ARGS` in a process of its own (from this checkout)."""
    full_env = dict(os.environ, PYTHONPATH=ROOT, **(env or {}))
    code = "import sys; from formation_jax._cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env=full_env, timeout=timeout, cwd=ROOT)


def _one_line_error(capsys, argv, flag):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err  # one line, no usage block, no traceback
    assert f"argument {flag}:" in err and "Traceback" not in err
    return err


@pytest.mark.parametrize(
    "argv,flag,shown",
    [
        (["demo", "--alt", "-100"], "--alt", "got -100"),
        (["demo", "--alt", "nan"], "--alt", "got nan"),
        (["demo", "--alt", "7e9"], "--alt", "got 7e9"),
        (["demo", "--alt", "high"], "--alt", "'high'"),
        (["demo", "--inc", "200"], "--inc", "[0, 180] deg"),
        (["demo", "--followers", "0"], "--followers", "[1, 100], got 0"),
        (["demo", "--followers", "-2"], "--followers", "got -2"),
        (["demo", "--followers", "2.5"], "--followers", "expected an integer"),
        (["demo", "--radius", "0"], "--radius", "(0, 100] km, got 0"),
        (["demo", "--radius", "nan"], "--radius", "got nan"),
        (["demo", "--radius", "-1"], "--radius", "got -1"),
        (["demo", "--orbits", "0"], "--orbits", "[2, 1000], got 0"),
        (["demo", "--orbits", "-1"], "--orbits", "got -1"),
        (["demo", "--orbits", "1"], "--orbits", "got 1"),
        (["demo", "--orbits", "30000"], "--orbits", "got 30000"),
        (["demo", "--plot", "/no/such/folder/fig.png"], "--plot", "does not exist"),
        (["demo", "--plot", "figure.txt"], "--plot", "figure format"),
        (["design", "--orbits", "1"], "--orbits", "[2, 200] orbits, got 1"),
        (["design", "--pco", "0"], "--pco", "got 0"),
        (["design", "--followers", "0"], "--followers", "got 0"),
        (["design", "--alt", "-5"], "--alt", "got -5"),
        (["design", "--plot", "/no/such/folder/fig.png"], "--plot/--out", "does not exist"),
    ],
)
def test_bad_flags_exit_2_with_one_line(capsys, argv, flag, shown):
    err = _one_line_error(capsys, argv, flag)
    assert shown in err


def test_unwritable_plot_path_is_refused_before_the_run(capsys, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        if os.access(folder, os.W_OK):  # running as root: permissions are not enforced
            pytest.skip("cannot make a folder unwritable here")
        start = time.perf_counter()
        _one_line_error(capsys, ["demo", "--plot", str(folder / "fig.png")], "--plot")
        assert time.perf_counter() - start < 2.0
    finally:
        folder.chmod(0o700)


def test_plot_without_matplotlib(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    err = _one_line_error(capsys, ["demo", "--plot", "fig.png"], "--plot")
    assert "pip install 'formation-jax[plot]'" in err


def test_library_errors_are_one_line_with_status_2(capsys, monkeypatch):
    """A combination the flags allow one by one but the library rejects still gives one
    line and status 2, not a traceback."""
    import formation_jax._cli as cli

    def rejects(args):
        raise ValueError("rel0: follower is inside the body, radius r_j (km), got 6000\nmore")

    monkeypatch.setattr(cli, "demo", rejects)
    assert main(["demo"]) == 2
    err = capsys.readouterr().err
    assert err == "formation-jax demo: error: rel0: follower is inside the body, radius r_j " \
        "(km), got 6000\n"


def test_help_is_fast_and_imports_nothing_heavy():
    """`--help` must not import JAX, diffrax or the library's computing modules."""
    code = (
        "import sys, time; t = time.perf_counter()\n"
        "from formation_jax._cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('jax', 'diffrax', 'equinox', 'numpy', 'formation_jax._propagate')"
        " if m in sys.modules]\n"
        "print('HEAVY', heavy, 'SECONDS', time.perf_counter() - t)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=ROOT), cwd=ROOT, timeout=60).stdout
    assert "HEAVY [] " in out, out
    assert float(out.split("SECONDS")[1]) < 1.0, out
    for sub in ("demo", "design"):
        res = _run(sub, "--help")
        assert res.returncode == 0 and "--plot" in res.stdout


@pytest.mark.slow
def test_design_runs_without_matplotlib_and_writes_no_figure(tmp_path):
    """`design` on a plain install: no --plot, so matplotlib is never needed (it is
    blocked here), and no file is written."""
    block = tmp_path / "block"
    block.mkdir()
    (block / "matplotlib.py").write_text("raise ImportError('matplotlib is not installed')\n")
    res = subprocess.run(
        [sys.executable, "-c",
         "import sys; from formation_jax._cli import main; sys.exit(main(sys.argv[1:]))",
         "design", "--orbits", "2"],
        capture_output=True, text=True, cwd=tmp_path, timeout=900,
        env=dict(os.environ, PYTHONPATH=f"{block}{os.pathsep}{ROOT}",
                 FORMATION_JAX_CACHE_DIR=str(tmp_path / "cache")),
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert "optimized" in res.stdout and "Figure" not in res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["block", "cache"]
    # The run filled the persistent compilation cache.
    assert any((tmp_path / "cache").iterdir())


def test_demo_figure(tmp_path):
    """The demo figure from synthetic relative orbits: every follower gets its own colour,
    marker and line style, and the legend names followers, leader and start markers."""
    np = pytest.importorskip("numpy")
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from formation_jax import _cli

    u = np.linspace(0, 2 * np.pi, 81)[:, None] + np.linspace(0, 2 * np.pi, 3, endpoint=False)
    rel = np.zeros(u.shape + (6,))
    rel[..., 0], rel[..., 1], rel[..., 2] = 0.5 * np.sin(u), np.cos(u), np.sin(u)
    saved = []
    real_close = plt.close
    plt.close = lambda fig=None: saved.append(fig)  # keep the figure to inspect it
    try:
        _cli._plot_relative(rel, rel * 1.01, tmp_path / "fig.png")
    finally:
        plt.close = real_close
    fig = saved[0]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["follower 0", "follower 1", "follower 2", "leader (LVLH origin)",
                      "start of each follower"]
    lines = [ln for ln in fig.axes[0].get_lines() if len(ln.get_xdata()) > 1]
    assert len({tuple(ln.get_color()) for ln in lines}) == 3
    assert len({ln.get_linestyle() for ln in lines}) == 3
    assert all(ax.get_xlabel().endswith("(km)") and ax.get_ylabel().endswith("(km)")
               for ax in fig.axes)
    assert fig._suptitle is not None and (tmp_path / "fig.png").stat().st_size > 20_000
    real_close(fig)


@pytest.mark.slow
def test_demo_with_plot(tmp_path):
    pytest.importorskip("matplotlib")
    fig = tmp_path / "demo.png"
    res = _run("demo", "--orbits", "2", "--followers", "2", "--plot", str(fig),
               env=dict(FORMATION_JAX_CACHE_DIR=str(tmp_path / "cache")))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "Hill/CW initial conditions" in res.stdout and "Designed" in res.stdout
    assert fig.stat().st_size > 20_000

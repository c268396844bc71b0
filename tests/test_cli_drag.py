"""`formation-jax demo --drag` runs and prints the differential-drag case."""

import re

from formation_jax._cli import main


def test_demo_drag_prints_the_drag_table(capsys):
    assert main(["demo", "--drag", "--orbits", "2", "--followers", "2"]) == 0
    out = capsys.readouterr().out
    assert "Differential drag at 400 km" in out
    rows = re.findall(r"^\s+\d+\s+[0-9.]+\s+[-0-9.e+]+\s+[-0-9.]+\s+[-0-9.]+", out, re.M)
    assert len(rows) == 2
    # The follower with the larger B moves ahead of the one with the smaller.
    shifts = [float(r.split()[3]) for r in rows]
    assert shifts[1] > shifts[0]
    assert "Differential-drag manoeuvre" in out

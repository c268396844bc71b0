"""Small helpers shared by the notebooks: drift of conserved quantities, log-scale time
series and plain-text tables. Nothing here knows about formation_jax."""

import matplotlib.pyplot as plt
import numpy as np


def relative_drift(q, axis=0):
    """|q(t) / q(t0) - 1| along `axis` (time), for a conserved quantity q."""
    q = np.asarray(q)
    q0 = np.take(q, [0], axis=axis)
    return np.abs(q / q0 - 1.0)


def grid(n, *, ncols=2, width=6.0, height=3.6, sharex=False, sharey=False):
    """A figure with `n` axes in rows of `ncols`; unused axes are hidden.
    Returns (fig, flat list of the n axes)."""
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(width * ncols, height * nrows),
        squeeze=False,
        sharex=sharex,
        sharey=sharey,
        constrained_layout=True,
    )
    axes = list(axes.ravel())
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def semilog_lines(
    ax, x, ys, labels, *, ylabel, xlabel=None, title=None, target=None, target_label=None, **kwargs
):
    """Plot the columns of `ys` (len(x), k) on a log y axis. Points that are exactly zero
    (e.g. a drift at t0) are left out, since a log axis cannot show them; `target` adds
    a dashed horizontal line."""
    ys = np.asarray(ys).reshape(len(x), -1)
    for y, label in zip(ys.T, labels, strict=True):
        keep = y > 0
        ax.semilogy(np.asarray(x)[keep], y[keep], label=label, **kwargs)
    if target is not None:
        ax.axhline(target, color="k", ls="--", lw=1, label=target_label)
    ax.set_ylabel(ylabel)
    if xlabel:
        ax.set_xlabel(xlabel)
    if title:
        ax.set_title(title)
    ax.grid(True, which="major", alpha=0.3)
    return ax


def table(rows, headers, floatfmt="{:.3g}"):
    """Rows of values as an aligned plain-text table (floats through `floatfmt`)."""
    cells = [[floatfmt.format(v) if isinstance(v, float) else str(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    line = "  ".join(f"{{:>{w}}}" for w in widths)
    out = [line.format(*headers), line.format(*("-" * w for w in widths))]
    out += [line.format(*r) for r in cells]
    return "\n".join(out)

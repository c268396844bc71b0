"""argparse types of the `formation-jax` command line, shared by its subcommands.

Standard library only, like the command line itself: a bad argument is answered before
JAX is imported.
"""

import argparse
import importlib.util
import math
import os

_PLOT_FORMATS = {"png", "pdf", "svg", "svgz", "eps", "ps", "jpg", "jpeg", "tif", "tiff",
                 "webp", "pgf"}


def real(lo=-math.inf, hi=math.inf, *, lo_open=False, unit=""):
    """An argparse type: a finite number in [lo, hi] (or (lo, hi] with `lo_open`)."""
    unit = f" {unit}" if unit else ""

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        too_low = value <= lo if lo_open else value < lo
        if not math.isfinite(value) or too_low or value > hi:
            left = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(
                f"must be a finite number in {left}{lo:g}, {hi:g}]{unit}, got {text}"
            )
        return value

    parse.__name__ = "number"
    return parse


def integer(lo, hi):
    """An argparse type: an integer in [lo, hi]."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be an integer in [{lo}, {hi}], got {text}")
        return value

    parse.__name__ = "integer"
    return parse


def plot_path(text):
    """An argparse type: a figure file that can be written, checked before any work
    (matplotlib installed, a known format, the folder exists and is writable)."""
    if text.lower() == "none":  # accepted for the old `design --plot none`
        return None
    try:
        found = importlib.util.find_spec("matplotlib") is not None
    except (ImportError, ValueError):  # a broken or blocked install
        found = False
    if not found:
        raise argparse.ArgumentTypeError("needs matplotlib: pip install 'formation-jax[plot]'")
    suffix = os.path.splitext(text)[1].lower().lstrip(".")
    if suffix not in _PLOT_FORMATS:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the file name must end in a figure format such as .png, .pdf or .svg"
        )
    folder = os.path.dirname(os.path.abspath(text))
    if not os.path.isdir(folder):
        raise argparse.ArgumentTypeError(f"{text!r}: folder {folder} does not exist")
    if os.path.isdir(text) or not os.access(folder, os.W_OK) or (
        os.path.exists(text) and not os.access(text, os.W_OK)
    ):
        raise argparse.ArgumentTypeError(f"{text!r} cannot be written")
    return text

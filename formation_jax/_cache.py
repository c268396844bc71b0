"""JAX's persistent compilation cache in a per-user folder."""

import os
import pathlib
import sys


def default_cache_dir() -> pathlib.Path:
    """The per-user cache folder: `$FORMATION_JAX_CACHE_DIR` if set, else
    `formation_jax/jax-cache` under the platform's user cache directory
    (`$XDG_CACHE_HOME` or `~/.cache` on Linux, `~/Library/Caches` on macOS,
    `%LOCALAPPDATA%` on Windows)."""
    env = os.environ.get("FORMATION_JAX_CACHE_DIR")
    if env:
        return pathlib.Path(env).expanduser()
    if sys.platform == "darwin":
        base = pathlib.Path.home() / "Library" / "Caches"
    elif os.name == "nt":
        local = pathlib.Path.home() / "AppData" / "Local"
        base = pathlib.Path(os.environ.get("LOCALAPPDATA", local))
    else:
        base = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache"))
    return base / "formation_jax" / "jax-cache"


def enable_compilation_cache(directory: str | os.PathLike | None = None) -> pathlib.Path:
    """Keep compiled kernels on disk so that later processes skip most compilation.

    Call once, before the first solve. This sets JAX's own persistent cache options
    (`jax_compilation_cache_dir`, and minimum compile time and entry size of zero so
    that every kernel of the library is kept); it is opt-in because it changes global
    JAX configuration, which the library otherwise never does. The `formation-jax`
    command line calls it.

    **Arguments:**

    - `directory`: cache folder; default `default_cache_dir()`.

    **Returns:** the folder used (created if needed).
    """
    import jax

    path = pathlib.Path(directory).expanduser() if directory is not None else default_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path

"""What each benchmark needs beyond the core install, and a clear stop when it is missing."""

import importlib.util
import sys

EXTRAS = {"bench": ("scipy", "heyoka")}


def require_extra(extra: str, script: str, modules: tuple[str, ...] | None = None) -> None:
    """Exit with an install hint unless every module of `extra` can be imported."""
    modules = EXTRAS[extra] if modules is None else modules
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        sys.exit(
            f"{script} needs the `{extra}` extra ({', '.join(missing)} not installed).\n"
            f'Install it from the repository root with: pip install -e ".[{extra}]"'
        )

"""The API reference's layout, computed from `formation_jax.__all__`: one page per
defining module, listing every public name defined there. Used by `gen_pages.py` (the
mkdocs-gen-files script) and by tests/test_public_api.py; imports no JAX."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "formation_jax"


def public_names() -> dict[str, str]:
    """name -> private module ("_propagate"): the table the package's lazy __getattr__
    uses (read from the TYPE_CHECKING block of its __init__.py; importing the package
    does not import JAX)."""
    import formation_jax

    return formation_jax._public_names()


def module_summary(module: str) -> str:
    """First paragraph of a private module's docstring."""
    path = PACKAGE / f"{module}.py"
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    return doc.split("\n\n")[0].replace("\n", " ").strip()


# Nicer titles for a few modules; any other module gets its name, capitalized.
_TITLES = {
    "_body": "Central body",
    "_cache": "Compilation cache",
    "_conventions": "Local orbital frames",
    "_frames": "LVLH frame and leader state",
    "_montecarlo": "Monte Carlo",
    "_oem": "CCSDS OEM files",
    "_propagate": "Propagation",
    "_relative": "Relative states",
    "_validate": "Input checks and warnings",
}


def page_title(module: str) -> str:
    return _TITLES.get(module, module.lstrip("_").replace("_", " ").capitalize())


def api_pages() -> dict[str, tuple[str, list[str]]]:
    """page path (under docs/) -> (module, sorted public names defined there)."""
    by_module: dict[str, list[str]] = {}
    for name, module in public_names().items():
        by_module.setdefault(module, []).append(name)
    return {
        f"api/{module.lstrip('_')}.md": (module, sorted(names, key=str.lower))
        for module, names in sorted(by_module.items())
    }


def page_text(module: str, names: list[str]) -> str:
    lines = [f"# {page_title(module)}", "", module_summary(module), ""]
    for name in names:
        # Documented under the public path, so headings and cross-references read
        # `formation_jax.name`, the way users call it.
        lines += [f"::: formation_jax.{name}", ""]
    return "\n".join(lines)


def index_text() -> str:
    lines = [
        "# API reference",
        "",
        "Every public name of `formation_jax` (`import formation_jax as fj`), grouped by the",
        "module that defines it. These pages are generated from `formation_jax.__all__` when",
        "the site is built, so a new public name appears here without an edit. Shapes are",
        "jaxtyping annotations: `Float[Array, \"T N 6\"]` is a float array of shape `(T, N, 6)`;",
        "`*batch` stands for any number of leading axes.",
        "",
        "| page | names |",
        "|---|---|",
    ]
    for path, (module, names) in api_pages().items():
        link = path.removeprefix("api/")
        shown = ", ".join(f"[`{n}`]({link}#formation_jax.{n})" for n in names)
        lines.append(f"| [{page_title(module)}]({link}) | {shown} |")
    return "\n".join(lines) + "\n"


def notebooks() -> list[pathlib.Path]:
    return sorted((ROOT / "notebooks").glob("[0-9]*.ipynb"))

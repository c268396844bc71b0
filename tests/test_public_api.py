"""The public API: every name in formation_jax.__all__ resolves, has its own docstring,
and has an entry in the generated API reference (docs/_api_pages.py, which the mkdocs
build turns into pages; `mkdocs build --strict` in CI fails on an unresolved entry)."""

import ast
import importlib.util
import json
import pathlib
import subprocess
import sys

import pytest

import formation_jax as fj

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _api_pages_module():
    spec = importlib.util.spec_from_file_location("_api_pages", ROOT / "docs" / "_api_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _own_docstring(module: str, name: str) -> str | None:
    """The docstring written for `name` in formation_jax/<module>.py: a def/class
    docstring, or the string literal right after a top-level assignment (an attribute
    docstring, which the API pages render)."""
    tree = ast.parse((ROOT / "formation_jax" / f"{module}.py").read_text(encoding="utf-8"))
    body = tree.body
    for k, node in enumerate(body):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            if node.name == name:
                return ast.get_docstring(node)
        targets = []
        if isinstance(node, ast.Assign):
            targets = [t.id for t in node.targets if isinstance(t, ast.Name)]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            targets = [node.target.id]
        if name in targets:
            nxt = body[k + 1] if k + 1 < len(body) else None
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
                if isinstance(nxt.value.value, str):
                    return nxt.value.value
            return None
    raise AssertionError(f"{name} is exported from {module} but not defined at its top level")


NAMES = sorted(fj.__all__)


def test_all_is_the_export_table():
    pages = _api_pages_module()
    assert sorted(pages.public_names()) == NAMES
    assert len(NAMES) == len(set(NAMES))


@pytest.mark.parametrize("name", NAMES)
def test_public_name_resolves_and_has_a_docstring(name):
    obj = getattr(fj, name)
    assert obj is not None
    module = _api_pages_module().public_names()[name]
    doc = _own_docstring(module, name)
    assert doc and len(doc.strip()) >= 20, f"formation_jax.{name} has no docstring of its own"


def test_every_public_name_has_an_api_entry():
    pages = _api_pages_module()
    layout = pages.api_pages()
    listed = {}
    for path, (module, names) in layout.items():
        text = pages.page_text(module, names)
        for name in names:
            assert f"::: formation_jax.{name}\n" in text
            listed[name] = path
    assert sorted(listed) == NAMES
    index = pages.index_text()
    for path in layout:
        assert path.removeprefix("api/") in index


def test_api_pages_are_in_the_site_navigation():
    # mkdocs.yml names the placeholder that docs/hooks.py fills from the same layout.
    text = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    assert "- API reference: []" in text and "hooks.py" in text and "gen_pages.py" in text


@pytest.mark.parametrize(
    "notebook", ["01_validation.ipynb", "02_linear_vs_nonlinear.ipynb", "04_monte_carlo.ipynb"]
)
def test_notebooks_use_only_the_public_api(notebook):
    cells = json.loads((ROOT / "notebooks" / notebook).read_text(encoding="utf-8"))["cells"]
    for cell in cells:
        if cell["cell_type"] != "code":
            continue
        src = "".join(cell["source"])
        assert "formation_jax._" not in src and "from formation_jax import" not in src, src[:300]


def test_import_is_lazy():
    # `import formation_jax` (and with it `formation-jax --help`) must not pay for JAX;
    # the first public name used imports what it needs.
    code = (
        "import sys, formation_jax as fj; assert 'jax' not in sys.modules, 'jax imported';"
        "fj.relative_to_frame; assert 'jax' in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)

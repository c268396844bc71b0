"""mkdocs-gen-files script: the API pages (from formation_jax.__all__) and the example
notebooks (copied from notebooks/, rendered by mkdocs-jupyter with their stored outputs)."""

import sys

import mkdocs_gen_files

sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
import _api_pages  # noqa: E402

nav_lines = []
for path, (module, names) in _api_pages.api_pages().items():
    with mkdocs_gen_files.open(path, "w") as f:
        f.write(_api_pages.page_text(module, names))
    mkdocs_gen_files.set_edit_path(path, f"../formation_jax/{module}.py")

with mkdocs_gen_files.open("api/index.md", "w") as f:
    f.write(_api_pages.index_text())

for nb in _api_pages.notebooks():
    with mkdocs_gen_files.open(f"examples/{nb.name}", "wb") as f:
        f.write(nb.read_bytes())

with mkdocs_gen_files.open("changelog.md", "w") as f:
    f.write((_api_pages.ROOT / "CHANGELOG.md").read_text(encoding="utf-8"))

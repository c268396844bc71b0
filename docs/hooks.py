"""mkdocs hook: put the generated API pages and the example notebooks in the navigation
(their files are written by gen_pages.py through mkdocs-gen-files)."""

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import _api_pages  # noqa: E402


def _notebook_title(path):
    for cell in json.loads(path.read_text(encoding="utf-8"))["cells"]:
        if cell["cell_type"] == "markdown":
            for line in "".join(cell["source"]).splitlines():
                if line.startswith("# "):
                    return line[2:].strip()
    return path.stem


def on_config(config):
    nav = config["nav"]
    for i, entry in enumerate(nav):
        if isinstance(entry, dict) and "API reference" in entry:
            pages = [{"Overview": "api/index.md"}]
            for path, (module, _) in _api_pages.api_pages().items():
                pages.append({_api_pages.page_title(module): path})
            nav[i] = {"API reference": pages}
        if isinstance(entry, dict) and "Examples" in entry:
            nav[i] = {
                "Examples": [
                    {_notebook_title(nb): f"examples/{nb.name}"} for nb in _api_pages.notebooks()
                ]
            }
    return config

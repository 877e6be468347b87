"""Sphinx configuration of the sb3-bisim documentation (``make docs``: warnings are errors).

Two things happen here besides the settings:
- ``notebooks/quickstart.ipynb`` (committed without outputs) is copied into ``docs/notebooks/`` and executed by myst-nb
  at its small sizes (``SB3_BISIM_NB_SMALL=1``, a few seconds), so the page shows real outputs;
- after reading, every public class and function of ``sb3_bisim`` (the names in a module's ``__all__``, or the public
  names a module without ``__all__`` defines) must be documented exactly once, or the build warns (and so fails).
"""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import os
import pkgutil
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))

import sb3_bisim  # noqa: E402

project = "sb3-bisim"
author = "sb3-bisim contributors"
copyright = "2026, sb3-bisim contributors"
release = sb3_bisim.__version__
version = release

extensions = [
    "myst_nb",  # Markdown pages (myst-parser) and the executed notebook
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "sphinx.ext.intersphinx",
]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**.ipynb_checkpoints"]
root_doc = "index"

html_theme = "sphinx_rtd_theme"
html_title = f"sb3-bisim {release}"
html_theme_options = {"navigation_depth": 3, "collapse_navigation": False}
html_static_path = ["_static"]
html_css_files = ["custom.css"]

myst_enable_extensions = ["dollarmath", "colon_fence"]
# command lines in running text keep their "--" (no en dashes, no curly quotes)
smartquotes = False
myst_heading_anchors = 3

# autodoc: signatures without the module path (the page names the module), type hints in the signature
add_module_names = False
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"members": True, "show-inheritance": True}
autoclass_content = "class"
# a method without its own docstring shows its signature only, not a third-party parent's docstring (gymnasium's)
autodoc_inherit_docstrings = False
napoleon_google_docstring = False
napoleon_numpy_docstring = False

# no network at build time (CI reaches only PyPI and Debian's apt): intersphinx gets no inventories
intersphinx_mapping: dict[str, tuple[str, str | None]] = {}

# the notebook: copied next to the pages (docs/notebooks/, git-ignored) with a note on the sizes it runs at, executed
# on every build in a temporary folder (its runs/ go there), an error in a cell fails the build
NOTEBOOK_SOURCE = ROOT / "notebooks" / "quickstart.ipynb"
NOTEBOOK_COPY = DOCS / "notebooks" / "quickstart.ipynb"
NOTEBOOK_NOTE = (
    "*This page is `notebooks/quickstart.ipynb`, executed when the documentation was built with "
    "`SB3_BISIM_NB_SMALL=1`: tiny sizes (2,000 transitions, 60 pretraining and 100 TD3+BC steps), so its numbers and "
    "curves show that the pipeline runs, not how well it learns. Run the notebook yourself for its default sizes, "
    "or see the results pages for measured scores.*"
)


def copy_notebook(source: Path, copy: Path) -> None:
    notebook = json.loads(source.read_text(encoding="utf-8"))
    note = {"cell_type": "markdown", "id": "docs-build-note", "metadata": {}, "source": [NOTEBOOK_NOTE]}
    notebook["cells"].insert(1, note)  # after the title cell, which names the page
    copy.parent.mkdir(exist_ok=True)
    text = json.dumps(notebook, indent=1, ensure_ascii=False) + "\n"
    if not copy.exists() or copy.read_text(encoding="utf-8") != text:
        copy.write_text(text, encoding="utf-8")


copy_notebook(NOTEBOOK_SOURCE, NOTEBOOK_COPY)
os.environ["SB3_BISIM_NB_SMALL"] = "1"
# the kernel inherits the environment: CI's MPLBACKEND=Agg would leave plt.show() without an image
os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
# tqdm's and rich's notes that ipywidgets is missing (their progress bars fall back to text) are not the notebook's
os.environ["PYTHONWARNINGS"] = 'ignore:IProgress not found,ignore:install "ipywidgets"'
nb_execution_mode = "force"
nb_execution_in_temp = True
nb_execution_timeout = 600
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_merge_streams = True


# the top-level names' table of docs/api/index.rst, from sb3_bisim.__all__ (so that it follows the package)
def write_toplevel_table(path: Path) -> None:
    rows = []
    for name in sb3_bisim.__all__:
        obj = getattr(sb3_bisim, name)
        if not (inspect.isclass(obj) or inspect.isfunction(obj)):
            continue
        role = "class" if inspect.isclass(obj) else "func"
        summary = (inspect.getdoc(obj) or "").split("\n\n")[0].replace("\n", " ")
        rows.append(f"   * - :py:{role}:`sb3_bisim.{name} <{obj.__module__}.{obj.__qualname__}>`\n     - {summary}")
    table = [".. list-table::", "   :header-rows: 1", "   :widths: 30 70", "", "   * - name", "     - what it is", *rows]
    text = "\n".join(table) + "\n"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


write_toplevel_table(DOCS / "api" / "toplevel.inc")


# --- every public class and function documented exactly once ------------------------------------------------------


def public_modules() -> list[str]:
    """``sb3_bisim`` and its importable submodules (``__main__`` modules aside)."""
    names = ["sb3_bisim"]
    for info in pkgutil.walk_packages(sb3_bisim.__path__, "sb3_bisim."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


@functools.cache
def public_objects(module_name: str) -> dict[str, object]:
    """The classes and functions ``module_name`` makes public: its ``__all__``, or the public names it defines."""
    module = importlib.import_module(module_name)
    exported = getattr(module, "__all__", None)
    if exported is None:
        exported = [name for name, obj in vars(module).items()
                    if not name.startswith("_") and getattr(obj, "__module__", None) == module_name]
    objects = {}
    for name in exported:
        obj = getattr(module, name)
        # a function a factory made (cli.common's argument parsers) is a value like a constant, not a definition
        if (inspect.isclass(obj) or inspect.isfunction(obj)) and "<locals>" not in obj.__qualname__:
            objects[f"{module_name}.{name}"] = obj
    return objects


# the module autodoc is documenting now: members imported from another module are documented there, not twice
_current_module: list[str] = [""]


def remember_module(app, what, name, obj, options, lines) -> None:
    if what == "module":
        _current_module[0] = name


def skip_reexports(app, what, name, obj, skip, options):
    """Skip a module member defined elsewhere (``from x import y`` re-exported in ``__all__``): x's page has it.

    A public class or function the module defines is kept even without a docstring (its signature is its doc).
    """
    if what == "module" and (inspect.isclass(obj) or inspect.isfunction(obj)):
        module_name = _current_module[0]
        if getattr(obj, "__module__", None) not in (None, module_name):
            return True
        if f"{module_name}.{name}" in public_objects(module_name):
            return False
    return skip


def check_api_coverage(app, env) -> None:
    from sphinx.util import logging

    logger = logging.getLogger("sb3_bisim.docs")
    documented: dict[int, list[str]] = {}
    for full_name, entry in env.get_domain("py").objects.items():
        if entry.aliased or entry.objtype not in ("class", "function", "exception"):
            continue
        module_name, _, attribute = full_name.rpartition(".")
        try:
            obj = getattr(importlib.import_module(module_name), attribute)
        except (ImportError, AttributeError):
            continue
        documented.setdefault(id(obj), []).append(full_name)
    reported: set[int] = set()  # one line per object, however many modules export it
    for module_name in public_modules():
        for full_name, obj in public_objects(module_name).items():
            names = documented.get(id(obj), [])
            if id(obj) in reported or len(names) == 1:
                continue
            reported.add(id(obj))
            if not names:
                logger.warning("%s is public but on no API page (add its module to a page under docs/api/)", full_name)
            else:
                logger.warning("%s is documented %d times: %s", full_name, len(names), ", ".join(sorted(names)))


def setup(app):
    app.connect("autodoc-process-docstring", remember_module)
    app.connect("autodoc-skip-member", skip_reexports)
    app.connect("env-check-consistency", check_api_coverage)
    return {"parallel_read_safe": False}

"""Sphinx configuration of the sb3-dvpmc documentation (MyST Markdown pages, autodoc API reference)."""

import os
import sys

# Document this checkout's package, not another installed copy.
sys.path.insert(0, os.path.abspath(".."))

with open(os.path.join(os.path.dirname(__file__), "..", "sb3_dvpmc", "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

project = "sb3-dvpmc"
author = "sb3-dvpmc contributors"
copyright = "2026, sb3-dvpmc contributors"
version = release = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
source_suffix = {".md": "markdown"}
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3

# Docstrings are in SB3's reST style (":param x:"); keep the order of the source.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"show-inheritance": True}

exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
html_theme = "sphinx_rtd_theme"
html_static_path = ["_static"]
html_title = f"sb3-dvpmc {release}"

"""Sphinx configuration of sbrl's documentation: the pages in Markdown (MyST), the API from the docstrings (autodoc)."""

project = "sbrl"
author = "the sbrl developers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.viewcode"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build"]
myst_heading_anchors = 3
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
html_theme = "alabaster"
# references to other projects' objects (torch, TorchRL, tensordict) resolve only with their inventories,
# which a build without network cannot fetch; sbrl's own references are checked (nitpicky)
nitpicky = True
nitpick_ignore_regex = [(r"py:.*", r"(?!sbrl\.).*"), (r"py:.*", r".*\._AcceptedKeys")]  # the losses' private key tables
autodoc_inherit_docstrings = False  # methods overriding other projects' (Gymnasium's step) keep only their own docs

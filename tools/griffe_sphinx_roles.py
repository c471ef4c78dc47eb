"""A griffe extension for the documentation site: Sphinx cross-reference roles in docstrings as code.

The docstrings are numpydoc, written to read well in ``help()`` and in Sphinx: they name other objects with
``:class:`MPCPolicy```, ``:meth:`~controllers.saved.save_agent```. mkdocstrings renders Markdown, where those roles
would show as raw text; this writes each as a code span (the last dotted part where the role has a ``~``).
"""

from __future__ import annotations

import re
from typing import Any

from griffe import Extension, Object

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const|ref|term):`(~?)([^`]+)`")


def plain(text: str) -> str:
    """``text`` with every Sphinx role written as a Markdown code span."""
    return ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)


class SphinxRoles(Extension):
    """Rewrite the roles in every object's docstring once griffe has loaded it."""

    def on_object(self, *, obj: Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain(obj.docstring.value)

"""A griffe extension for the API reference: lists in the docstrings render as lists.

The docstrings write a list straight under its lead-in line (`**Arguments:**` then `- ...`), as
plain text reads best; Python-Markdown starts a list only after a blank line. This inserts that
blank line (outside code fences) before the docstrings are rendered. Loaded by mkdocstrings
(`extensions:` in `mkdocs.yml`).
"""

from __future__ import annotations

import re

import griffe

_ITEM = re.compile(r"^\s*(?:[-*+]|\d+\.)\s")
_FENCE = re.compile(r"^\s*(```|~~~)")


def loosen_lists(text: str) -> str:
    """`text` with a blank line before every list that directly follows a paragraph line."""
    out: list[str] = []
    in_fence = in_list = False
    for line in text.splitlines():
        if _FENCE.match(line):
            in_fence = not in_fence
        elif not in_fence:
            if _ITEM.match(line):
                if out and out[-1].strip() and not in_list:
                    out.append("")
                in_list = True
            elif not line.strip():
                pass
            elif not line.startswith((" ", "\t")) and out and not out[-1].strip():
                in_list = False  # an unindented paragraph after a blank line ends the list
        out.append(line)
    return "\n".join(out)


class LooseLists(griffe.Extension):
    """Applies `loosen_lists` to every docstring griffe loads."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = loosen_lists(obj.docstring.value)

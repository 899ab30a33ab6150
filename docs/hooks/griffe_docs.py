"""A griffe extension for the API reference, loaded by mkdocstrings (`extensions:` in `mkdocs.yml`).

- Lists in the docstrings render as lists. The docstrings write a list straight under its
  lead-in line (`**Arguments:**` then `- ...`), and may go on with an unindented paragraph
  straight after it, as plain text reads best; Python-Markdown starts a list only after a blank
  line, and would take that paragraph into the last item. This inserts the blank lines (outside
  code fences).
- A parameter whose default is a private module constant (`max_steps=_DEFAULT_MAX_STEPS`) shows
  the constant's value, which is what a reader wants to know.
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
            elif not line.startswith((" ", "\t")) and in_list:
                # an unindented line ends the list (its items' own lines are indented), e.g.
                # `**Returns:**` straight after the last argument
                if out and out[-1].strip():
                    out.append("")
                in_list = False
        out.append(line)
    return "\n".join(out)


def _functions(obj: griffe.Object):
    for member in obj.members.values():
        if member.is_alias:
            continue
        if member.is_function:
            yield member
        elif member.is_class or member.is_module:
            yield from _functions(member)


class DocsExtension(griffe.Extension):
    """`loosen_lists` on every docstring; private constants as defaults by their values."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = loosen_lists(obj.docstring.value)

    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        for func in _functions(pkg):
            for param in func.parameters:
                name = str(param.default) if param.default is not None else ""
                const = func.module.members.get(name) if name.startswith("_") else None
                if const is not None and not const.is_alias and const.is_attribute \
                        and const.value is not None:
                    param.default = const.value

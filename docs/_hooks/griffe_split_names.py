"""A griffe extension for the API reference: the library's docstrings as Google style and Markdown read them.

- ``low, high: text`` in an ``Args:`` section documents both names. The library's docstrings give parameters that
  share a meaning one entry (``low, high: action bounds.``). Google style has one name per entry, so griffe would
  see a parameter called ``"low, high"`` that is not in the signature. Such an entry (its continuation lines too)
  is copied once per name.
- Sphinx roles (``:class:`~safe_marl.safety.SafetyLayer```, ``:func:`x```) become code spans (`SafetyLayer`),
  which Markdown shows; it would print the role's text as it is.

Both rewrite the docstring before griffe parses it.
"""

import re

import griffe

_SECTION = re.compile(r"^(\s*)(Args|Arguments|Parameters|Attributes|Keyword Args):\s*$")
_SHARED = re.compile(r"^(\s+)(\*{0,2}\w+(?:, \*{0,2}\w+)+): (.*)$")
_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj):`(~?)([\w.]+)(?:\(\))?`")


def plain_roles(text: str) -> str:
    """``:class:`~a.b.C``` -> ```C```, ``:func:`a.b```` -> ```a.b```: Sphinx roles as Markdown code spans."""
    return _ROLE.sub(lambda m: f"`{m.group(2).rsplit('.', 1)[-1] if m.group(1) else m.group(2)}`", text)


def split_shared_entries(text: str) -> str:
    """``text`` with every ``a, b: ...`` entry of an Args-like section written as one entry per name."""
    lines, out, i, section = text.splitlines(), [], 0, None
    while i < len(lines):
        line = lines[i]
        header = _SECTION.match(line)
        if header:
            section = len(header.group(1))
        elif line.strip() and section is not None and len(line) - len(line.lstrip()) <= section:
            section = None
        match = _SHARED.match(line) if section is not None else None
        if not match:
            out.append(line)
            i += 1
            continue
        indent, names, first = match.groups()
        j = i + 1
        while j < len(lines) and lines[j].strip() and len(lines[j]) - len(lines[j].lstrip()) > len(indent):
            j += 1
        for name in names.split(", "):
            out += [f"{indent}{name}: {first}", *lines[i + 1:j]]
        i = j
    return "\n".join(out)


class SplitSharedEntries(griffe.Extension):
    """Rewrites shared ``Args:`` entries of every object before its docstring is parsed."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(split_shared_entries(obj.docstring.value))

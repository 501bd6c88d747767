"""A parser for the subset of YAML the compose files are kept in (the project does not depend on
PyYAML): block mappings, lists of scalars, plain and quoted scalars, comments. Anything else
raises :class:`YamlSubsetError`, so a compose file that leaves the subset fails loudly instead of
being misread. Used by tests/test_deploy.py and tests/tls_helpers.py.
"""

from __future__ import annotations

import json
import re


class YamlSubsetError(ValueError):
    pass


def _strip_comment(line: str) -> str:
    quote = None
    for i, c in enumerate(line):
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip()
    return line.rstrip()


def _split_key(content: str, lineno: int):
    """``key: value`` or ``key:`` -> (key, value or ''); None if the line is not a mapping entry."""
    quote = None
    for i, c in enumerate(content):
        if quote:
            if c == quote:
                quote = None
        elif c in "\"'":
            quote = c
        elif c == ":" and (i + 1 == len(content) or content[i + 1] == " "):
            key = _scalar(content[:i].strip(), lineno)
            if not isinstance(key, str) or not key:
                raise YamlSubsetError(f"line {lineno}: bad key {content[:i]!r}")
            return key, content[i + 1:].strip()
    return None


def _scalar(text: str, lineno: int):
    if text[:1] in ("{", "[", "&", "*", "|", ">", "!", "%", "@", "`"):
        raise YamlSubsetError(f"line {lineno}: {text!r} is outside the YAML subset (flow, anchor, block scalar, tag)")
    if text.startswith('"'):
        if len(text) < 2 or not text.endswith('"'):
            raise YamlSubsetError(f"line {lineno}: unterminated string {text!r}")
        return json.loads(text)
    if text.startswith("'"):
        if len(text) < 2 or not text.endswith("'"):
            raise YamlSubsetError(f"line {lineno}: unterminated string {text!r}")
        return text[1:-1].replace("''", "'")
    if text in ("", "~", "null"):
        return None
    if text in ("true", "false"):
        return text == "true"
    if re.fullmatch(r"[-+]?[0-9]+", text):
        return int(text)
    return text


def load_yaml_subset(text: str):
    """Parse block-style YAML: nested mappings, lists of scalars, plain/quoted scalars, comments.

    Anything else (flow collections, anchors, block scalars, lists of mappings, tabs) raises
    :class:`YamlSubsetError`, so a change of the compose file outside the subset fails loudly
    instead of being misread.
    """
    lines = []
    for n, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw[: len(raw) - len(raw.lstrip())]:
            raise YamlSubsetError(f"line {n}: tab in indentation")
        content = _strip_comment(raw)
        if content.strip() in ("", "---"):
            continue
        lines.append((len(content) - len(content.lstrip(" ")), content.strip(), n))

    def block(i: int, indent: int):
        if lines[i][1].startswith("- ") or lines[i][1] == "-":
            return seq(i, indent)
        return mapping(i, indent)

    def seq(i: int, indent: int):
        out = []
        while i < len(lines) and lines[i][0] == indent and (lines[i][1].startswith("- ") or lines[i][1] == "-"):
            item, n = lines[i][1][1:].strip(), lines[i][2]
            if item == "" or _split_key(item, n) is not None:
                raise YamlSubsetError(f"line {n}: only lists of scalars are in the subset")
            out.append(_scalar(item, n))
            i += 1
        return out, i

    def mapping(i: int, indent: int):
        out = {}
        while i < len(lines) and lines[i][0] == indent:
            _, content, n = lines[i]
            kv = _split_key(content, n)
            if kv is None:
                raise YamlSubsetError(f"line {n}: expected 'key: value', got {content!r}")
            key, value = kv
            if key in out:
                raise YamlSubsetError(f"line {n}: duplicate key {key!r}")
            i += 1
            if value:
                out[key] = _scalar(value, n)
            elif i < len(lines) and (lines[i][0] > indent or (lines[i][0] == indent and lines[i][1].startswith("- "))):
                out[key], i = block(i, lines[i][0])
            else:
                out[key] = None
        return out, i

    if not lines:
        return None
    if lines[0][0] != 0:
        raise YamlSubsetError(f"line {lines[0][2]}: the document must start at column 0")
    doc, i = block(0, 0)
    if i != len(lines):
        raise YamlSubsetError(f"line {lines[i][2]}: bad indentation")
    return doc

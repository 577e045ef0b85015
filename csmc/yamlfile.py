"""YAML read strictly: a key given twice is an error (PyYAML keeps the last one silently); errors name the file."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

MERGE = "tag:yaml.org,2002:merge"


class _UniqueKeys(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with the same key twice; keys brought in by a merge (`<<`) may repeat,
    but `<<` itself is a key too: given twice, PyYAML would let the second's keys win silently.

    The check runs in flatten_mapping, which sees each mapping's own keys first: PyYAML flattens an
    anchored mapping in place when an alias merges it, so its keys read later include the merged ones.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._checked: set[int] = set()  # the mappings whose own keys were checked

    def flatten_mapping(self, node: yaml.MappingNode) -> None:
        if id(node) not in self._checked:
            self._checked.add(id(node))
            seen: dict[tuple[str, str], int] = {}
            for key_node, _ in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    continue
                key = (key_node.tag, key_node.value)
                if key in seen:
                    merge = "; merge several mappings as <<: [*a, *b]" if key_node.tag == MERGE else ""
                    raise yaml.constructor.ConstructorError(
                        "while reading a mapping",
                        node.start_mark,
                        f"found key {key_node.value!r} again (first on line {seen[key] + 1}); expected each key once"
                        f"{merge}",
                        key_node.start_mark,
                    )
                seen[key] = key_node.start_mark.line
        super().flatten_mapping(node)


# YAML 1.2 floats in exponent form without a dot or an exponent sign (5e-2, 1E6, 1.5e3), which PyYAML's
# YAML 1.1 resolver leaves as strings
_UniqueKeys.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def load_yaml(path: Path, what: str) -> Any:
    """The document in `path`; ValueError naming the file when it is not UTF-8 or not valid YAML."""
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc}); expected a YAML {what}") from None
    loader = _UniqueKeys(text)
    loader.name = str(path)  # the marks in its errors name the file, not "<unicode string>"
    try:
        return loader.get_single_data()
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: a scalar resolved as a date that is none (2026-13-45)
        raise ValueError(f"{path}: not valid YAML: {exc}") from None
    finally:
        loader.dispose()

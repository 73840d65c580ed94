"""Reading a case file without letting the file decide how long that takes.

A case file is a few kB. Before anything is built from it this module

* caps the input at ``MAX_BYTES`` (read at most that much + 1 byte, so a pipe or ``/dev/stdin`` works
  and a huge file is never read in whole),
* caps the nesting depth at ``MAX_DEPTH`` while composing (PyYAML composes recursively: 5000 ``[``
  would end in RecursionError),
* caps the size of the document *after alias expansion* at ``MAX_NODES`` (a "billion laughs" file
  is small, but every later pass walks the expanded tree) and refuses recursive aliases,
* rejects duplicate mapping keys (PyYAML keeps the last one silently), naming the key path and lines.

Problems are raised as :class:`YamlLimitError` with one message per problem.
"""
from __future__ import annotations

import yaml
from yaml.nodes import MappingNode, ScalarNode, SequenceNode

MAX_BYTES = 4 * 1024 * 1024
MAX_DEPTH = 64
MAX_NODES = 200_000


class YamlLimitError(Exception):
    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("; ".join(self.errors))


class _Loader(yaml.SafeLoader):
    _depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise YamlLimitError([f"<case>: line {mark.line + 1}: nested deeper than {MAX_DEPTH} levels"])
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


def _key_text(node) -> str:
    return str(node.value) if isinstance(node, ScalarNode) else f"<{node.id} key>"


def _check_tree(root) -> list[str]:
    """Expanded size (memoised per node, so shared aliases cost nothing to count), depth through
    aliases, recursive aliases and duplicate keys."""
    errors: list[str] = []
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def walk(node, path: str, depth: int) -> int:
        nid = id(node)
        if nid in sizes:
            return sizes[nid]
        if nid in active:
            errors.append(f"{path or '<case>'}: line {node.start_mark.line + 1}: an alias refers to itself "
                          "(recursive structure)")
            raise _Stop
        if depth > MAX_DEPTH:
            errors.append(f"{path or '<case>'}: nested deeper than {MAX_DEPTH} levels (through aliases)")
            raise _Stop
        active.add(nid)
        total = 1
        if isinstance(node, SequenceNode):
            for i, child in enumerate(node.value):
                total += walk(child, f"{path}[{i}]", depth + 1)
                if total > MAX_NODES:
                    break
        elif isinstance(node, MappingNode):
            seen: dict[str, int] = {}
            for k, v in node.value:
                key = _key_text(k)
                sub = f"{path}.{key}" if path else key
                if isinstance(k, ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    if key in seen:
                        errors.append(f"{sub}: duplicate key (line {seen[key]} and line {k.start_mark.line + 1}); "
                                      "give each key once")
                    else:
                        seen[key] = k.start_mark.line + 1
                total += walk(k, sub, depth + 1) + walk(v, sub, depth + 1)
                if total > MAX_NODES:
                    break
        active.discard(nid)
        sizes[nid] = total
        if total > MAX_NODES:
            errors.append(f"{path or '<case>'}: the document expands to more than {MAX_NODES:,} values "
                          "(aliases included); a case file is far smaller")
            raise _Stop
        return total

    try:
        walk(root, "", 0)
    except _Stop:
        pass
    return errors


class _Stop(Exception):
    pass


def read_limited(path) -> bytes:
    """At most MAX_BYTES of a file, pipe or device; YamlLimitError beyond that."""
    with open(path, "rb") as f:
        data = f.read(MAX_BYTES + 1)
    if len(data) > MAX_BYTES:
        raise YamlLimitError([f"<case>: {path} is larger than {MAX_BYTES // (1024 * 1024)} MiB; a case file "
                              "is a few kB"])
    return data


def safe_load(text):
    """yaml.safe_load with the limits above. Raises YamlLimitError or yaml.YAMLError."""
    if isinstance(text, bytes) and len(text) > MAX_BYTES or isinstance(text, str) and len(text) > MAX_BYTES:
        raise YamlLimitError([f"<case>: input larger than {MAX_BYTES // (1024 * 1024)} MiB"])
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        errors = _check_tree(node)
        if errors:
            raise YamlLimitError(errors)
        return loader.construct_document(node)
    except RecursionError:  # pragma: no cover - guarded by MAX_DEPTH
        raise YamlLimitError(["<case>: nested too deeply"]) from None
    finally:
        loader.dispose()

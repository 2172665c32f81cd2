"""model's rooms (its top-level modules and folders) import each other without a cycle, function-level imports
included, so each room can be read, tested and replaced from the bottom up."""

import ast
from pathlib import Path

MODEL = Path(__file__).resolve().parents[2] / "model"


def _room(module: str) -> str | None:
    """The room of a dotted module name under model (``model.reach.field`` -> ``reach``), else None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "model" and len(parts) > 1 else None


def room_graph() -> dict[str, set[str]]:
    """room -> the other rooms its files import, from every import statement anywhere in the file."""
    graph: dict[str, set[str]] = {}
    for path in MODEL.rglob("*.py"):
        rel = path.relative_to(MODEL.parent).with_suffix("")
        own = _room(".".join(rel.parts))
        if own is None or own == "__init__":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            for name in names:
                other = _room(name)
                if other and other != own:
                    graph.setdefault(own, set()).add(other)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}}) is None


def test_model_rooms_have_no_import_cycle():
    cycle = _cycle(room_graph())
    assert cycle is None, " -> ".join(cycle)

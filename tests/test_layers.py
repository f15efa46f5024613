"""The layers of pyproject.toml's [tool.importlinter] hold (issue 18): no module imports from
a layer above its own, none is excused, and the profiler and the control law stay pure
computation. A new arrow up fails here with its name and line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_no_import_runs_up_a_layer() -> None:
    lint = Path(sys.executable).parent / "lint-imports"
    done = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "0 broken" in done.stdout


def test_no_arrow_up_is_excused() -> None:
    """An `ignored_imports` entry would let an arrow up pass the contract unseen."""
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    excused = {c["name"]: c[k] for c in tool["contracts"]
               for k in ("ignored_imports", "ignore_imports") if c.get(k)}
    assert not excused, excused


def _circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm), iterative:
    each is a circle of imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    group = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        group.append(w)
                        if w == v:
                            break
                    if len(group) > 1:
                        found.append(sorted(group))
    return found


def test_the_circle_finder_finds_a_circle() -> None:
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_two_modules_import_each_other_round_a_circle() -> None:
    """Issue 18's two circles (the fake camera and its render worker; the simulated cell and
    its peers' process) are broken; imports only a type checker reads do not count. A
    package importing its own modules (its __init__) is not a circle either."""
    import grimp

    graph = grimp.build_graph("cellctl", "devices", exclude_type_checking_imports=True,
                              cache_dir=None)

    def related(a: str, b: str) -> bool:
        return a.startswith(b + ".") or b.startswith(a + ".")

    edges = {m: {d for d in graph.find_modules_directly_imported_by(m)
                 if d in graph.modules and not related(m, d)} for m in graph.modules}
    assert _circles(edges) == []

"""The architecture stays visible: no import cycles inside rodyn_ros, and serving, the nodes, the model and
the evaluation never import the training code (a node process must not load it)."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / 'rodyn_ros'


def import_graph() -> dict[str, set[str]]:
    """Module -> rodyn_ros modules it imports (top level or inside functions)."""
    mods = {}
    for p in ROOT.rglob('*.py'):
        parts = p.relative_to(ROOT.parent).with_suffix('').parts
        mods['.'.join(parts[:-1] if parts[-1] == '__init__' else parts)] = p
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        pkg = m if p.name == '__init__.py' else m.rsplit('.', 1)[0]
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split('.')[:len(pkg.split('.')) - node.level + 1]
                    target = '.'.join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ''
                for alias in node.names:
                    for cand in (f'{target}.{alias.name}', target):
                        if cand in mods and cand != m:
                            graph[m].add(cand)
                            break
            elif isinstance(node, ast.Import):
                graph[m].update(a.name for a in node.names if a.name in mods)
    return graph


def test_no_import_cycles():
    graph = import_graph()
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(u: str, path: list[str]) -> None:
        state[u] = 1
        path.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                cycles.append(path[path.index(v):] + [v])
            elif not state.get(v):
                visit(v, path)
        path.pop()
        state[u] = 2

    for m in sorted(graph):
        if not state.get(m):
            visit(m, [])
    assert not cycles, cycles


def test_serving_model_eval_and_nodes_never_import_training():
    graph = import_graph()
    offenders = {m: sorted(d for d in deps if d.startswith('rodyn_ros.train'))
                 for m, deps in graph.items()
                 if m.split('.')[1:2] and m.split('.')[1] in ('model', 'serving', 'nodes', 'eval', 'runtime')}
    assert not {m: d for m, d in offenders.items() if d}

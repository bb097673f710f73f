"""The package's layers, read from its imports: no import circles, what flies (core), the ROS
layer (ros) and the synthetic scenes (sim) never import evaluation or the CLI, and argparse (its
parsers and Namespaces) only in the CLI."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / 'openpano_ros'
LONG_MODULE_LINES = 420  # a module longer than this says why in its docstring ("longer than most ...")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


MODULES = {module_name(p): p for p in ROOT.rglob('*.py')}


def _type_checking_only(node: ast.AST, parents: dict) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and 'TYPE_CHECKING' in ast.unparse(node.test):
            return True
    return False


def imports_of(name: str) -> set[str]:
    """The package's modules `name` imports anywhere in its body (function-level imports too;
    not those under `if TYPE_CHECKING`)."""
    tree = ast.parse(MODULES[name].read_text())
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    package = name if MODULES[name].name == '__init__.py' else name.rpartition('.')[0]
    found = set()
    for node in ast.walk(tree):
        if _type_checking_only(node, parents):
            continue
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                parts = package.split('.')
                base = '.'.join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            found |= {f'{base}.{a.name}' if f'{base}.{a.name}' in MODULES else base for a in node.names}
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: imports_of(name) for name in MODULES}


def test_no_module_imports_itself_through_a_circle():
    state, circles = {}, []

    def visit(name, stack):
        state[name] = 'open'
        for other in sorted(GRAPH[name]):
            if state.get(other) == 'open':
                circles.append(stack[stack.index(other):] + [other])
            elif other not in state:
                visit(other, stack + [other])
        state[name] = 'done'

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [name])
    assert not circles, circles


@pytest.mark.parametrize('layer, forbidden', [
    ('openpano_ros.core', ('openpano_ros.ros', 'openpano_ros.sim', 'openpano_ros.evaluation', 'openpano_ros.cli')),
    ('openpano_ros.ros', ('openpano_ros.evaluation', 'openpano_ros.cli')),
    ('openpano_ros.sim', ('openpano_ros.ros', 'openpano_ros.evaluation', 'openpano_ros.cli')),
    ('openpano_ros.evaluation', ('openpano_ros.cli',)),
])
def test_layers_import_only_downwards(layer, forbidden):
    wrong = {(name, other) for name, others in GRAPH.items() if name == layer or name.startswith(layer + '.')
             for other in others if other.startswith(forbidden)}
    assert not wrong, sorted(wrong)


def test_the_graph_sees_the_known_imports():
    """The reader itself: a known import of each kind is found (a broken reader would pass the tests above)."""
    assert 'openpano_ros.core.formation.protocol' in GRAPH['openpano_ros.core.pipeline.scheduler']
    assert 'openpano_ros.core.formation.methods.seam' in GRAPH['openpano_ros.core.formation.methods.depth']
    assert 'openpano_ros.evaluation.bench' in GRAPH['openpano_ros.evaluation.node_bench']  # function level


def outside_imports(name: str) -> set[str]:
    """The top-level names of what `name` imports from outside the package (every import, typing-only too)."""
    found = set()
    for node in ast.walk(ast.parse(MODULES[name].read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name.split('.')[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.split('.')[0])
    return found


def test_only_the_cli_imports_argparse():
    """Parsers and Namespaces stay in cli/; the modules below take typed options."""
    cli = 'openpano_ros.cli'
    outside = sorted(name for name in MODULES if name != cli and not name.startswith(cli + '.')
                     and 'argparse' in outside_imports(name))
    assert not outside, outside
    assert 'argparse' in outside_imports('openpano_ros.cli.main')  # the reader sees it
    assert 'argparse' in outside_imports('openpano_ros.cli.navigation')


def test_long_modules_say_why():
    long = [name for name, path in MODULES.items() if len(path.read_text().splitlines()) > LONG_MODULE_LINES
            and 'longer than most' not in (ast.get_docstring(ast.parse(path.read_text())) or '').lower()]
    assert not long, long

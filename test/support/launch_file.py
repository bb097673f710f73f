"""The launch file's names, read from its syntax tree without the `launch` package (not on PyPI)."""
import ast
from pathlib import Path

from support.paths import REPO

LAUNCH_FILE = REPO / 'launch' / 'openpano.launch.py'


def launch_names(path: Path = LAUNCH_FILE) -> dict:
    """The launch file's module constants (PACKAGE, PARAMS_FILES, FASTDDS_PROFILE, ARGUMENTS, ...) and its
    `_node(executable, {parameter: argument})` calls, read from its syntax tree."""
    tree = ast.parse(path.read_text(), str(path))
    names = {target.id: ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
             for target in node.targets if isinstance(target, ast.Name)}
    names['nodes'] = {call.args[0].value: ast.literal_eval(call.args[1]) for call in ast.walk(tree)
                      if isinstance(call, ast.Call) and getattr(call.func, 'id', '') == '_node'}
    names['docstring'] = ast.get_docstring(tree)
    return names

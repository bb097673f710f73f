"""package.xml against the code: every third-party import is declared under its rosdep key (run time
for the package and the launch file, test time for the tests), nothing is declared that nothing uses,
and every key is one checked against rosdistro (test/rosdep_keys.txt)."""
import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNTIME_ROOTS = ('openpano_ros', 'launch')
TEST_ROOT = 'test'
# import name -> rosdep key
IMPORT_KEYS = {
    'rclpy': 'rclpy', 'rcl_interfaces': 'rcl_interfaces', 'ament_index_python': 'ament_index_python',
    'std_msgs': 'std_msgs', 'sensor_msgs': 'sensor_msgs', 'geometry_msgs': 'geometry_msgs',
    'diagnostic_msgs': 'diagnostic_msgs', 'tf2_msgs': 'tf2_msgs', 'launch': 'launch', 'launch_ros': 'launch_ros',
    'lifecycle_msgs': 'lifecycle_msgs', 'builtin_interfaces': 'builtin_interfaces', 'rosgraph_msgs': 'rosgraph_msgs',
    'numpy': 'python3-numpy', 'cv2': 'python3-opencv', 'yaml': 'python3-yaml', 'numba': 'python3-numba',
    'rosbags': 'python3-rosbags-pip', 'pymavlink': 'python3-pymavlink-pip',
    'pytest': 'python3-pytest', 'skimage': 'python3-skimage',
}
# imported, but not dependencies of the package
NOT_DEPENDENCIES = {
    'openpano_ros': 'this package',
    '_typeshed': "the type checkers' stub-only module (no run time package), imported under TYPE_CHECKING",
    'colcon_core': 'colcon, the build tool that test_install drives (skipped without it)',
    'colcon_ros': 'colcon, the build tool that test_install drives (skipped without it)',
    'mcap': 'pip test extra only: the second MCAP reader in test/robustness/test_bags.py (skipped without it)',
    'av': 'pip only (no rosdep key in rosdep/python.yaml): `replay --video`, imported when asked for, one line '
          'naming `pip install av` without it',
    'ray': "pip extra `cluster` only (no rosdep key): `replay --engine ray`, imported when asked for, one line naming "
           "`pip install 'openpano_ros[cluster]'` without it",
}
# declared, but never imported
DECLARED_WITHOUT_IMPORT = {'ros2launch': 'the `ros2 launch` command that runs launch/openpano.launch.py'}
DEPEND_TAGS = {'depend': {'exec', 'test'}, 'exec_depend': {'exec'}, 'test_depend': {'test'}}
DYNAMIC_IMPORTS = ('importorskip', 'find_spec', 'import_module')


def valid_keys() -> set[str]:
    lines = (line.split('#')[0].split() for line in (REPO / 'test' / 'rosdep_keys.txt').read_text().splitlines())
    return {words[0] for words in lines if words}


def imported_names(path: Path) -> set[str]:
    """Top-level names of absolute imports, and of modules named in importorskip / find_spec / import_module."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split('.')[0])
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, 'attr', getattr(node.func, 'id', '')) in DYNAMIC_IMPORTS):
            names.add(node.args[0].value.split('.')[0])
    return names


def third_party_imports(root: str) -> dict[str, set[str]]:
    """import name -> files under `root` that import it (standard library and the tests' own modules and
    helper package left out)."""
    tests = REPO / TEST_ROOT
    local = {p.stem for p in tests.rglob('*.py')} | {p.parent.name for p in tests.rglob('__init__.py')} | {TEST_ROOT}
    found: dict[str, set[str]] = {}
    for path in sorted((REPO / root).rglob('*.py')):
        for name in imported_names(path) - set(sys.stdlib_module_names) - local:
            found.setdefault(name, set()).add(str(path.relative_to(REPO)))
    return found


def declared() -> dict[str, set[str]]:
    """rosdep key -> {'exec', 'test'} as package.xml declares it."""
    root = ET.parse(REPO / 'package.xml').getroot()
    keys: dict[str, set[str]] = {}
    for tag, kinds in DEPEND_TAGS.items():
        for element in root.iter(tag):
            keys.setdefault(element.text.strip(), set()).update(kinds)
    return keys


def _keys(imports: dict[str, set[str]]) -> set[str]:
    unknown = {name: files for name, files in imports.items() if name not in IMPORT_KEYS | NOT_DEPENDENCIES}
    assert not unknown, f'imports without a rosdep key in IMPORT_KEYS: {unknown}'
    return {IMPORT_KEYS[name] for name in imports if name in IMPORT_KEYS}


def test_the_scan_sees_the_imports():
    runtime = {name for root in RUNTIME_ROOTS for name in third_party_imports(root)}
    assert {'rclpy', 'numpy', 'cv2', 'pymavlink', 'rosbags', 'rcl_interfaces', 'launch_ros', 'tf2_msgs'} <= runtime
    assert {'pytest', 'skimage'} <= set(third_party_imports(TEST_ROOT))
    assert 'support' not in third_party_imports(TEST_ROOT) and 'os' not in runtime


def test_package_xml_declares_what_the_code_imports_and_nothing_else():
    keys = declared()
    runtime = set().union(*(_keys(third_party_imports(root)) for root in RUNTIME_ROOTS))
    tests = _keys(third_party_imports(TEST_ROOT))
    missing_runtime = sorted(k for k in runtime if 'exec' not in keys.get(k, ()))
    missing_test = sorted(k for k in tests - runtime if not keys.get(k))
    assert not missing_runtime, f'imported by the package or launch file but not an exec_depend: {missing_runtime}'
    assert not missing_test, f'imported by the tests but not a test_depend: {missing_test}'
    unused = sorted(set(keys) - runtime - tests - set(DECLARED_WITHOUT_IMPORT))
    assert not unused, f'declared in package.xml but imported nowhere: {unused}'
    assert set(DECLARED_WITHOUT_IMPORT) <= {k for k, kinds in keys.items() if 'exec' in kinds}


def test_every_key_is_a_checked_rosdistro_key():
    valid = valid_keys()
    assert {'python3-pymavlink-pip', 'python3-rosbags-pip', 'rclpy'} <= valid
    assert 'python3-pymavlink' not in valid  # the key rosdep cannot resolve
    assert not sorted(set(declared()) - valid), 'package.xml keys not in test/rosdep_keys.txt'
    assert not sorted(set(IMPORT_KEYS.values()) - valid), 'IMPORT_KEYS values not in test/rosdep_keys.txt'


def test_package_xml_is_an_ament_python_format_3_package():
    root = ET.parse(REPO / 'package.xml').getroot()
    assert root.tag == 'package' and root.get('format') == '3'
    assert root.findtext('name') == 'openpano_ros'
    assert root.findtext('export/build_type') == 'ament_python'


def test_the_version_has_one_source():
    """package.xml's version is what setup.py installs and what the package reports."""
    import openpano_ros
    declared = ET.parse(REPO / 'package.xml').getroot().findtext('version')
    assert openpano_ros.__version__ == declared
    assert "version=VERSION" in (REPO / 'setup.py').read_text() and "version='" not in (REPO / 'setup.py').read_text()

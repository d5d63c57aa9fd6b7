"""Packaging checks: what colcon, rosdep and ``ros2 run`` rely on in package.xml, setup.py, setup.cfg."""

import ast
import configparser
import runpy
from pathlib import Path

import pytest
import setuptools
from catkin_pkg.package import parse_package

ROOT = Path(__file__).resolve().parents[1]
NAME = 'cbc_ros'
EXEC_DEPENDS = {'rclpy', 'sensor_msgs', 'std_msgs', 'std_srvs', 'geometry_msgs', 'visualization_msgs',
                'diagnostic_msgs', 'python3-numpy', 'python3-scipy', 'python3-meshio'}
NODES = {'compliance_estimator', 'deformation_server', 'phantom_scanner'}
ROS_MODULES = {'rclpy', 'sensor_msgs', 'std_msgs', 'std_srvs', 'geometry_msgs', 'builtin_interfaces',
               'visualization_msgs', 'diagnostic_msgs'}


@pytest.fixture(scope='module')
def package():
    """package.xml parsed and validated by catkin_pkg, as colcon-ros does."""
    return parse_package(str(ROOT / 'package.xml'))


@pytest.fixture(scope='module')
def setup_kwargs():
    """The keyword arguments setup.py hands to setuptools.setup, run from the package root."""
    captured = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(ROOT)
        mp.setattr(setuptools, 'setup', lambda **kwargs: captured.update(kwargs))
        runpy.run_path(str(ROOT / 'setup.py'), run_name='__main__')
    return captured


def test_package_xml_is_a_valid_format_3_ament_python_package(package):
    assert package.name == NAME
    assert package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    assert [str(lic) for lic in package.licenses] == ['Apache-2.0']


def test_package_xml_declares_run_and_test_dependencies(package):
    assert EXEC_DEPENDS <= {dep.name for dep in package.exec_depends}
    assert 'python3-pytest' in {dep.name for dep in package.test_depends}
    assert {'launch', 'launch_ros'} <= {dep.name for dep in package.exec_depends}
    assert 'launch_testing' in {dep.name for dep in package.test_depends}


def test_setup_py_agrees_with_package_xml(package, setup_kwargs):
    assert setup_kwargs['name'] == package.name
    assert setup_kwargs['version'] == package.version
    assert setup_kwargs['license'] == str(package.licenses[0])
    assert setup_kwargs['maintainer_email'] in {m.email for m in package.maintainers}


def test_setup_py_finds_the_core_and_ros_packages_but_not_the_tests(setup_kwargs):
    packages = set(setup_kwargs['packages'])
    assert {NAME, NAME + '.core', NAME + '.ros'} <= packages
    assert not any(p == 'test' or p.startswith('test.') for p in packages)


def test_setup_py_installs_index_marker_manifest_config_and_meshes(setup_kwargs):
    data = {dest: list(files) for dest, files in setup_kwargs['data_files']}
    assert (ROOT / 'resource' / NAME).is_file()
    assert data['share/ament_index/resource_index/packages'] == ['resource/' + NAME]
    assert data['share/' + NAME] == ['package.xml']
    configs = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / 'config').glob('*.yaml'))
    assert data['share/' + NAME + '/config'] == configs
    meshes = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / 'meshes').glob('*')
                    if p.is_file() and not p.name.startswith('.'))
    assert data['share/' + NAME + '/meshes'] == meshes
    assert data['share/' + NAME + '/launch'] == ['launch/demo.launch.py']


def test_executables_are_scripts_that_run_the_nodes_main_functions(setup_kwargs):
    """bin/<node>: a shell script (copied as it is, also by --symlink-install) starting python3 -S on
    cbc_ros.ros.nodes.<node>.main (issue 24 item 11: no console script's 100 ms before the first line)."""
    assert 'console_scripts' not in setup_kwargs.get('entry_points', {})
    assert sorted(setup_kwargs['scripts']) == sorted('bin/' + node for node in NODES)
    for node in NODES:
        text = (ROOT / 'bin' / node).read_text()
        assert text.startswith('#!/bin/sh\n') and ' -S -c ' in text, node
        assert f'from {NAME}.ros.nodes.{node} import main' in text, node
        assert (ROOT / 'bin' / node).stat().st_mode & 0o111, f'bin/{node} is not executable'


def test_setup_cfg_puts_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / 'setup.cfg')
    assert cfg['develop']['script_dir'] == '$base/lib/' + NAME
    assert cfg['install']['install_scripts'] == '$base/lib/' + NAME


def _imported_roots(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def test_core_imports_no_ros():
    offenders = []
    for path in sorted((ROOT / NAME / 'core').rglob('*.py')):
        for module in _imported_roots(path):
            if module.split('.')[0] in ROS_MODULES or module.startswith(NAME + '.ros'):
                offenders.append(f'{path.relative_to(ROOT)} imports {module}')
    assert not offenders, offenders


def test_colcon_install_space_is_an_ament_package():
    prefix = ROOT / 'install' / NAME
    if not prefix.is_dir():
        pytest.skip('not built: run `make setup` (colcon build) first')
    marker = prefix / 'share/ament_index/resource_index/packages' / NAME
    assert marker.is_file(), 'colcon built cbc_ros as plain Python, not ament_python'
    assert (prefix / 'share' / NAME / 'package.xml').is_file()
    installed = {p.name for p in (prefix / 'lib' / NAME).iterdir()}
    assert NODES <= installed


LAUNCH = ROOT / 'launch' / 'demo.launch.py'


def _launch_calls(tree, name):
    """The keyword arguments of every call of ``name`` in ``tree``: literals, and module-level constants
    by their value."""
    consts = {t.id: n.value.value for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
              for t in n.targets if isinstance(t, ast.Name)}
    value = lambda v: v.value if isinstance(v, ast.Constant) else consts.get(getattr(v, 'id', None))  # noqa: E731
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == name:
            yield {kw.arg: value(kw.value) for kw in node.keywords if value(kw.value) is not None}


def test_demo_launch_file_uses_launch_names_only_and_starts_the_three_nodes(setup_kwargs):
    """launch_ros is not installable here: the file parses, imports only launch / launch_ros, defines
    generate_launch_description, and its Nodes name declared executables and existing parameter files."""
    tree = ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))
    roots = {m.split('.')[0] for m in _imported_roots(LAUNCH)}
    assert roots == {'launch', 'launch_ros'}, roots
    assert 'generate_launch_description' in {f.name for f in tree.body if isinstance(f, ast.FunctionDef)}
    nodes = list(_launch_calls(tree, 'Node'))
    declared = {Path(s).name for s in setup_kwargs['scripts']}
    assert sorted(n['executable'] for n in nodes) == sorted(NODES) and set(NODES) <= declared
    assert all(n['package'] == NAME for n in nodes)
    defaults = {a['default_value'] for a in _launch_calls(tree, 'DeclareLaunchArgument') if 'default_value' in a}
    assert 'pelvis' in defaults
    for suffix in ('.yaml', '_roi.yaml'):                  # _config(scene, suffix) with scene := pelvis
        assert (ROOT / 'config' / ('pelvis' + suffix)).is_file()
        assert f"_config(scene, '{suffix}')" in LAUNCH.read_text()

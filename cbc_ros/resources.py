"""Where the package's shipped files are: share/cbc_ros of an install, else the source tree.

No ROS client library here: ``ament_index_python`` (pure Python) is used when present, so the
experiments and benchmarks find the shipped meshes both from a source checkout and from an install.
"""
from __future__ import annotations

from pathlib import Path

PACKAGE = "cbc_ros"
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_dir() -> Path | None:
    """share/cbc_ros of the installed package, or None when it is not on AMENT_PREFIX_PATH (or that is not
    set: outside a sourced ROS environment the source tree's files are used)."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(PACKAGE))
    except (PackageNotFoundError, OSError):      # OSError: AMENT_PREFIX_PATH not set or empty
        return None


def _find(kind: str, name: str, as_given: bool) -> Path:
    share = share_dir()
    candidates = ([Path(name)] if as_given else []) + ([share / kind / name] if share else []) + \
        [SOURCE_ROOT / kind / name]
    for path in candidates:
        if path.is_file():
            return path
    hint = "" if share else ("; cbc_ros is not on AMENT_PREFIX_PATH: source the install space (source "
                             "install/setup.bash) or the project's scripts/with_env.sh, or give a path")
    raise FileNotFoundError(f"{kind} file {name!r} not found (looked in {[str(p) for p in candidates]}){hint}")


def resolve_mesh(name: str) -> Path:
    """A mesh path: as given if it exists, else in share/cbc_ros/meshes, else in the source tree."""
    return _find("meshes", str(name), True)


def config_file(name: str) -> Path:
    """A parameter file of the package (share/cbc_ros/config, else the source tree)."""
    return _find("config", name, False)

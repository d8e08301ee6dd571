"""Locate the files esd_ros ships (scenarios, parameters, URDF) in any kind of install."""

from __future__ import annotations

from collections.abc import Mapping
import os
from pathlib import Path
import sys
from typing import Any

from esd_ros.contract.errors import EsdError

PACKAGE_NAME = 'esd_ros'
SHARE_ENV_VAR = 'ESD_ROS_SHARE'


def _candidates() -> list[Path]:
    candidates: list[Path] = []
    override = os.environ.get(SHARE_ENV_VAR)
    if override:
        candidates.append(Path(override))
    # A source checkout or an editable install: the repo root sits beside the package.
    repo_root = Path(__file__).resolve().parents[2]   # esd_ros/core/resources.py
    if (repo_root / 'package.xml').is_file():
        candidates.append(repo_root)
    # colcon / ament installs: <prefix>/share/esd_ros for every prefix on AMENT_PREFIX_PATH.
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / 'share' / PACKAGE_NAME)
    # pip installs put data_files under the environment prefix.
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE_NAME)
    return candidates


class ShareDirectoryError(EsdError, FileNotFoundError):
    """The package's data files (config/, urdf/) are not where any install puts them."""


def share_directory() -> Path:
    """
    Return the directory that holds config/, urdf/ and package.xml.

    :return: the first existing candidate (env override, source tree, ament prefix, sys.prefix).
    :raises ShareDirectoryError: when no candidate holds the package files.
    """
    tried = _candidates()
    for candidate in tried:
        if (candidate / 'config').is_dir():
            return candidate
    raise ShareDirectoryError(
        f'esd_ros share directory not found; looked in: {", ".join(str(p) for p in tried)}; '
        f'set {SHARE_ENV_VAR} to the directory holding config/'
    )


def scenario_directory() -> Path:
    """:return: the directory of the bundled scenarios (config/scenarios)."""
    return share_directory() / 'config' / 'scenarios'


def bundled_scenario_names() -> list[str]:
    """:return: names of the bundled scenarios, sorted (e.g. scenario1..scenario4)."""
    return sorted(path.stem for path in scenario_directory().glob('*.yaml'))


def parameters_file() -> Path:
    """:return: the default node parameter file (config/params.yaml)."""
    return share_directory() / 'config' / 'params.yaml'


def urdf_file() -> Path:
    """:return: the endoscope URDF."""
    return share_directory() / 'urdf' / 'esd_endoscope.urdf'


# A params file block key that matches a node of this name in any namespace (rcl matches a key
# against the fully qualified node name: a bare ``planner`` would miss ``/arm1/planner``).
ANY_NAMESPACE_PREFIX = '/**/'


def parameter_blocks(document: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """
    Read a ROS 2 parameter file's blocks by node name.

    :param document: the parsed YAML (keys ``/**/planner``, ``planner`` or ``/planner``).
    :return: node name -> its ``ros__parameters``; blocks for other namespaces are left out.
    """
    blocks: dict[str, dict[str, Any]] = {}
    for key, block in document.items():
        name = str(key)
        if name.startswith(ANY_NAMESPACE_PREFIX):
            name = name[len(ANY_NAMESPACE_PREFIX):]
        name = name.lstrip('/')
        if '/' in name or not isinstance(block, Mapping):
            continue
        blocks[name] = dict(block.get('ros__parameters', {}))
    return blocks

"""Where installed resources live: the source tree when run from a checkout, else the ament share folder."""
from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = 'rodyn_ros'
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_dirs() -> list[Path]:
    """Candidate roots holding `config/`, most specific first."""
    dirs = [_SOURCE_ROOT]
    try:   # a colcon / full ROS install
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            dirs.append(Path(get_package_share_directory(PACKAGE)))
        except (PackageNotFoundError, OSError):   # OSError: AMENT_PREFIX_PATH unset (plain venv)
            pass
    except ImportError:
        pass
    # installed with --prefix P: this file is P/lib/pythonX.Y/site-packages/rodyn_ros/paths.py
    here = Path(__file__).resolve()
    if len(here.parents) > 4:
        dirs.append(here.parents[4] / 'share' / PACKAGE)
    dirs.append(Path(sys.prefix) / 'share' / PACKAGE)
    return dirs


def config_path(name: str) -> Path:
    """The packaged YAML `config/<name>`; raises FileNotFoundError listing where it looked."""
    tried = [d / 'config' / name for d in share_dirs()]
    for p in tried:
        if p.is_file():
            return p
    raise FileNotFoundError(f'config/{name} not found; looked in: ' + ', '.join(str(p) for p in tried))


def model_path(name: str) -> Path:
    """A bundled checkpoint prefix `models/<name>` (e.g. 'default/world_model'); FileNotFoundError if absent."""
    tried = [d / 'models' / name for d in share_dirs()]
    for p in tried:
        if p.with_name(p.name + '.json').is_file():
            return p
    raise FileNotFoundError(f'bundled checkpoint models/{name} not found; looked in: '
                            + ', '.join(str(p) for p in tried))

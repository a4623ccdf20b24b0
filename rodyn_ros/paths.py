"""Where installed resources live: the source tree when run from a checkout, else the ament share folder."""
from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = 'rodyn_ros'
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_dirs() -> list[Path]:
    """Candidate roots holding `config/`, `models/`, `launch/` and `samples/`, most specific first."""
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


def checkpoint_path(prefix: str | Path) -> Path:
    """A checkpoint prefix from a config: as given when it exists there (relative to the working directory),
    else, for 'models/<name>', the bundled one (so a config's 'models/default/world_model' works from any
    directory and from an installed package); otherwise as given, for the loader to report."""
    p = Path(prefix)
    if p.with_name(p.name + '.json').is_file() or p.is_absolute() or p.parts[:1] != ('models',):
        return p
    try:
        return model_path(str(Path(*p.parts[1:])))
    except FileNotFoundError:
        return p


DEFAULT_BAG = 'metaworld_push_bag'


def sample_path(name: str = DEFAULT_BAG) -> Path:
    """Packaged sample data `samples/<name>` (a file or a folder, e.g. the sample bag); FileNotFoundError if absent."""
    tried = [d / 'samples' / name for d in share_dirs()]
    for p in tried:
        if p.exists():
            return p
    raise FileNotFoundError(f'samples/{name} not found; looked in: ' + ', '.join(str(p) for p in tried))


def launch_path(name: str = 'predictor.launch.py') -> Path:
    """A packaged launch file `launch/<name>`; FileNotFoundError if absent."""
    tried = [d / 'launch' / name for d in share_dirs()]
    for p in tried:
        if p.is_file():
            return p
    raise FileNotFoundError(f'launch/{name} not found; looked in: ' + ', '.join(str(p) for p in tried))

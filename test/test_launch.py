"""launch/predictor.launch.py, the player's packaged default bag and its clean Ctrl-C.

The launch file is checked two ways: always by parsing it (`ast`: it defines generate_launch_description and
declares exactly the arguments its docstring documents, with the config's topic defaults), and, where ROS 2's
`launch` / `launch_ros` are importable (a full ROS install; not on PyPI), by loading and describing it.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from child_process import interrupt_after, restore_sigint

from rodyn_ros import paths
from rodyn_ros.serving.params import PredictorParams, specs

REPO = Path(__file__).resolve().parents[1]
LAUNCH = REPO / 'launch' / 'predictor.launch.py'


def _tree() -> ast.Module:
    return ast.parse(LAUNCH.read_text(), filename=str(LAUNCH))


def _documented_args() -> set[str]:
    """Argument names in the docstring's `Arguments` block (names at the start of an indented line)."""
    doc = ast.get_docstring(_tree())
    block = doc.split('Arguments', 1)[1].split('\n\n', 1)[0]
    names = set()
    for line in block.splitlines()[1:]:
        m = re.match(r'^  ([a-z_][a-z_, ]*?)(?::|\s{2,}|$)', line)
        if m:
            names.update(n.strip() for n in m.group(1).split(',') if n.strip())
    return names


def _topics_literal() -> dict[str, tuple[str, str]]:
    for node in _tree().body:
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == 'TOPICS' for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError('TOPICS not found')


def _declared_args() -> set[str]:
    names = set()
    for node in ast.walk(_tree()):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == 'DeclareLaunchArgument':
            first = node.args[0]
            if isinstance(first, ast.Constant):
                names.add(first.value)
            else:   # DeclareLaunchArgument(name, ...) for name in TOPICS
                names.update(_topics_literal())
    return names


def test_launch_file_parses_and_declares_what_it_documents():
    tree = _tree()
    funcs = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert 'generate_launch_description' in funcs
    documented = _documented_args()
    assert {'params_file', 'player', 'bag', 'loop', 'output_prefix', 'color_topic'} <= documented
    assert _declared_args() == documented


def test_launch_file_starts_a_managed_predictor_and_takes_it_to_active():
    """lifecycle:=true: the predictor as a launch_ros LifecycleNode with the parameter lifecycle true, a
    configure event at start and an activate event once it reaches inactive; the plain Node otherwise."""
    tree = _tree()
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    names = {c.func.id for c in calls}
    assert {'LifecycleNode', 'ChangeState', 'OnStateTransition', 'EmitEvent', 'UnlessCondition'} <= names
    transitions = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr.startswith('TRANSITION_')}
    assert transitions == {'TRANSITION_CONFIGURE', 'TRANSITION_ACTIVATE'}
    managed = next(c for c in calls if c.func.id == 'LifecycleNode')
    kw = {k.arg: k.value for k in managed.keywords}
    assert ast.literal_eval(kw['name']) == 'rodyn_predictor' and 'namespace' in kw
    assert any(isinstance(d, ast.Dict) and any(getattr(k, 'value', None) == 'lifecycle' and
                                               getattr(v, 'value', None) is True for k, v in zip(d.keys, d.values))
               for d in ast.walk(kw['parameters']))
    goal = next(c for c in calls if c.func.id == 'OnStateTransition')
    assert ast.literal_eval({k.arg: k.value for k in goal.keywords}['goal_state']) == 'inactive'
    assert 'lifecycle' in _declared_args()


def test_launch_topic_defaults_are_the_config_defaults():
    config = yaml.safe_load(paths.config_path('predictor.yaml').read_text())['/**']['ros__parameters']
    known = {s.name for s in specs(PredictorParams)}
    for name, (default, _) in _topics_literal().items():
        assert name in known, name
        assert config[name] == default, name


def _ros_launch():
    """launch + launch_ros from a ROS install, or skip (the repo's launch/ folder is no such package)."""
    launch = pytest.importorskip('launch_ros', reason='launch_ros is not importable (no full ROS 2 install)')
    try:
        from launch import LaunchDescription  # noqa: F401
    except ImportError:
        pytest.skip('launch is not importable (no full ROS 2 install)')
    return launch


def test_launch_file_loads_and_describes(monkeypatch):
    _ros_launch()
    import launch.actions

    import launch

    LaunchDescription, DeclareLaunchArgument = launch.LaunchDescription, launch.actions.DeclareLaunchArgument

    spec = importlib.util.spec_from_file_location('predictor_launch', LAUNCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, '_share', lambda: REPO)    # the checkout stands in for share/rodyn_ros
    ld = module.generate_launch_description()
    assert isinstance(ld, LaunchDescription)
    declared = {a.name for a in ld.entities if isinstance(a, DeclareLaunchArgument)}
    assert declared == _documented_args()
    defaults = {a.name: ''.join(s.describe() for s in a.default_value) for a in ld.entities
                if isinstance(a, DeclareLaunchArgument)}
    assert 'predictor.yaml' in defaults['params_file'] and 'metaworld_push_bag' in defaults['bag']
    nodes = [e for e in ld.entities if type(e).__name__ == 'Node']
    assert len(nodes) == 2


def test_player_defaults_to_the_packaged_sample_bag():
    from rodyn_ros.nodes.player import parse_cli

    source, overrides = parse_cli([])
    assert source == paths.sample_path('metaworld_push_bag') and source.is_dir()
    assert any(p.suffix == '.mcap' for p in source.iterdir())
    assert overrides == []
    assert parse_cli(['x.mcap'])[0] == Path('x.mcap')


def test_player_without_argument_plays_and_stops_cleanly_on_ctrl_c():
    """No SOURCE: the sample bag plays; SIGINT: exit 0 and no rosout error (nothing logged after shutdown)."""
    env = {**os.environ, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
           'ROS_DOMAIN_ID': str(int(os.environ.get('ROS_DOMAIN_ID', '0')) % 50 + 160)}
    proc = subprocess.Popen([sys.executable, '-m', 'rodyn_ros.nodes.player', '--ros-args', '-p', 'loop:=true',
                             '-p', 'start_delay_s:=0.0'], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=restore_sigint)
    out = interrupt_after(proc, 'playing', 1.0)   # imports + opening the bag, then some playback
    assert 'playing' in out, out
    assert proc.returncode == 0, out
    assert 'Failed to publish log message' not in out and 'context is invalid' not in out, out


def test_every_command_line_has_a_help_page(capsys):
    """`rodyn --help`, `rodyn COMMAND --help` for every subcommand, `predictor --help` and `player --help` print
    usage and exit 0 (argparse %-formats help strings: a bare '%' once crashed `rodyn --help`); the predictor
    refuses a stray argument instead of starting with it ignored."""
    from rodyn_ros import cli

    with pytest.raises(SystemExit) as done:
        cli.main(['--help'])
    top = capsys.readouterr().out
    assert done.value.code == 0 and 'Wilson 95% interval' in top
    commands = re.findall(r'^    ([a-z][a-z0-9-]+)\s', top, re.M)
    assert {'bag2dataset', 'sim', 'train-tokenizer', 'evaluate', 'synthesize', 'mbrl'} <= set(commands), commands
    for name in commands:
        with pytest.raises(SystemExit) as done:
            cli.main([name, '--help'])
        assert done.value.code == 0 and f'rodyn {name}' in capsys.readouterr().out, name
    env = {**os.environ, 'PYTHONPATH': str(REPO)}
    for node in ('predictor', 'player'):
        run = subprocess.run([sys.executable, '-m', f'rodyn_ros.nodes.{node}', '--help'], capture_output=True,
                             text=True, env=env, timeout=120)
        assert run.returncode == 0 and 'usage:' in run.stdout, (node, run.stdout, run.stderr)
        if node == 'predictor':
            assert 'inference_process (default True)' in run.stdout and 'ready:' not in run.stdout + run.stderr
    run = subprocess.run([sys.executable, '-m', 'rodyn_ros.nodes.predictor', '--bogus'], capture_output=True,
                         text=True, env=env, timeout=120)
    assert run.returncode == 2 and 'unrecognized arguments: --bogus' in run.stderr, run.stderr


def test_impossible_numbers_and_devices_are_refused_before_any_work(tmp_path, capsys):
    """Numeric options are checked by argparse (exit 2, the option named); a horizon past the checkpoint's
    max_future_frames and a device this machine does not have are one-line errors before any rollout, and
    --out is created (or refused) before the work, not after it."""
    from rodyn_ros import cli

    wm = str(paths.model_path('default/world_model'))
    data = str(REPO / 'samples' / 'metaworld_64.zarr')
    ev = ['evaluate', '--checkpoint', wm, '--data', data, '--out', str(tmp_path / 'ev')]
    for bad in (['--samples', '0'], ['--temperature', 'nan'], ['--top-k', '-5'], ['--max-windows', '0'],
                ['--horizon', '0'], ['--horizon', 'x']):
        with pytest.raises(SystemExit) as done:
            cli.main(ev + bad)
        assert done.value.code == 2 and f'argument {bad[0]}' in capsys.readouterr().err, bad
    for cmd in (['eval-tokenizer', '--checkpoint', wm, '--data', data, '--max-batches', '0'],
                ['eval-rewards', '--checkpoint', wm, '--data', data, '--samples', '0']):
        with pytest.raises(SystemExit) as done:
            cli.main(cmd)
        assert done.value.code == 2
    capsys.readouterr()
    (tmp_path / 'a_file').write_text('x\n')
    # past max_future_frames evaluate slides its context (a long-horizon curve); past the episodes it cannot
    for cmd, expect in ((ev + ['--horizon', '999'], 'no window of 1001 frames'),
                        (['eval-rewards', '--checkpoint', wm, '--data', data, '--horizon', '99'],
                         "exceeds the checkpoint's max_future_frames (8)"),
                        (ev[:-1] + [str(tmp_path / 'a_file'), '--max-windows', '1'], 'File exists'),
                        (ev + ['--device', 'tpu'], "device 'tpu' is not a device"),
                        (['train-tokenizer', '--data', data, '--out', str(tmp_path / 'run'), '--steps', '1',
                          '--device', 'cuda:7'], 'device')):
        assert cli.main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert expect in err and 'Traceback' not in err, (cmd, err)
    assert not (tmp_path / 'ev').exists()        # a refused evaluation leaves no empty --out behind


def test_config_checkpoints_resolve_from_any_directory_and_tasks_are_checked_first(tmp_path, monkeypatch):
    """A config's 'models/default/world_model' (mbrl, eval-ranking) is the bundled checkpoint when the working
    directory has none; a path that exists, or is not under models/, is kept as given. An unknown task is
    refused before any checkpoint is read."""
    from rodyn_ros.config import ConfigError
    from rodyn_ros.eval.ranking import RankingConfig, evaluate_ranking
    from rodyn_ros.paths import checkpoint_path, model_path
    from rodyn_ros.rl.mbrl import MBRLConfig, run_mbrl

    monkeypatch.chdir(tmp_path)
    assert checkpoint_path('models/default/world_model') == model_path('default/world_model')
    assert checkpoint_path('runs/x/world_model') == Path('runs/x/world_model')
    mine = tmp_path / 'models' / 'default'
    mine.mkdir(parents=True)
    (mine / 'world_model.json').write_text('{}')
    assert checkpoint_path('models/default/world_model') == Path('models/default/world_model')   # the user's own
    with pytest.raises(ConfigError, match="unknown task"):
        evaluate_ranking(RankingConfig(checkpoint='/nonexistent/world_model', tasks=['nope']), progress=False)
    with pytest.raises(ConfigError, match="unknown task 'nope'"):
        run_mbrl(MBRLConfig(checkpoint='/nonexistent/world_model', task='nope', out=str(tmp_path / 'mb')),
                 progress=False)
    assert not (tmp_path / 'mb').exists()

"""`rodyn`: the umbrella command line. Each subcommand lives in the module that implements it."""
from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from .config import ConfigError


def main(argv: Sequence[str] | None = None) -> int:
    from . import export
    from .control import mpc
    from .data import bag2dataset, check_store
    from .data.bag_source import BagError
    from .data.clip_store import ClipStoreError
    from .eval import clouds as eval_clouds
    from .eval import motion_oracle
    from .eval import ranking as eval_ranking
    from .eval import reconstruction as eval_tokenizer
    from .eval import rewards as eval_rewards
    from .eval import rollouts as eval_world_model
    from .model.checkpoint import CheckpointError
    from .policy import evaluate as eval_policy
    from .policy import experiment as imitation
    from .policy import train as train_policy
    from .rl import mbrl
    from .runtime import keep_freed_memory
    from .sim import cli as sim_cli
    from .synth import dp3_export, synthesize
    from .train import ar as train_ar
    from .train import reconstruction as train_tokenizer
    from .train import segmentation as train_mask

    keep_freed_memory()   # before any work: glibc's malloc keeps freed tensor memory (runtime.py)
    logging.basicConfig(level=os.environ.get('RODYN_LOG_LEVEL', 'WARNING'), format='%(levelname)s %(message)s')
    parser = argparse.ArgumentParser(prog='rodyn', description='RoDyn world model tools')
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    commands = {
        'bag2dataset': (bag2dataset.build_parser, bag2dataset.run,
                        'convert rosbag2 / mcap demos into a clip store'),
        'check-store': (check_store.build_parser, check_store.run,
                        "a clip store's health: metadata and every committed chunk, nothing changed"),
        'sim': (sim_cli.build_parser, sim_cli.run,
                'scripted Meta-World demonstrations (any of the 50 scripted tasks; --list-tasks) into a clip store'),
        'train-tokenizer': (train_tokenizer.build_parser, train_tokenizer.run,
                            'train the Robot-Dynamic tokenizer (DDP under torchrun)'),
        'eval-tokenizer': (eval_tokenizer.build_parser, eval_tokenizer.run,
                           'reconstruction metrics of a tokenizer checkpoint'),
        'train-ar': (train_ar.build_parser, train_ar.run,
                     'train the mask-guided autoregressive world model on a frozen tokenizer'),
        'train-mask': (train_mask.build_parser, train_mask.run,
                       'train the learned robot-mask extractor the predictor node uses'),
        'evaluate': (eval_world_model.build_parser, eval_world_model.run,
                     'imagined vs real futures on held-out windows, with baselines and ablations'),
        'eval-rewards': (eval_rewards.build_parser, eval_rewards.run,
                         'the reward head: predicted vs real step reward on held-out windows'),
        'eval-clouds': (eval_clouds.build_parser, eval_clouds.run,
                        'imagined whole episodes as point clouds: real object / robot points kept within 2 cm'),
        'motion-oracle': (motion_oracle.build_parser, motion_oracle.run,
                          'how much moving the reference could gain on moved objects: copy, centroid and best shift'),
        'eval-ranking': (eval_ranking.build_parser, eval_ranking.run,
                         'imagined vs real returns of noisy scripted episodes on held-out layouts (Spearman per task)'),
        'mbrl': (mbrl.build_parser, mbrl.run,
                 'MBPO-style DrQ-v2 with the world model as a learned simulator, and a real-only baseline'),
        'mpc': (mpc.build_parser, mpc.run,
                'model-predictive control in Meta-World: CEM with the real simulator, the world model, random plans'),
        'train-policy': (train_policy.build_parser, train_policy.run,
                         'train the point-cloud policy (DP3-style) on DP3-layout demos, real and/or imagined'),
        'eval-policy': (eval_policy.build_parser, eval_policy.run,
                        'a policy closed loop in Meta-World on held-out layouts: success rate, Wilson 95% interval'),
        'imitation': (imitation.build_parser, imitation.run,
                      'the imitation experiment: real / imagined / null / real+imagined / state-only policies'),
        'export': (export.build_parser, export.run, 'copy a checkpoint for shipping (optionally float16)'),
        'synthesize': (synthesize.build_parser, synthesize.run,
                       'imagine demos forward from their recorded actions into a clip store (imagined episodes)'),
        'export-dp3': (dp3_export.build_parser, dp3_export.run,
                       "a clip store (real / imagined) into 3D Diffusion Policy's zarr layout with point clouds"),
    }
    for name, (build, _, help_text) in commands.items():
        # help strings are %-formatted by argparse (description is not): 'Wilson 95% interval' must be '95%%'
        build(sub.add_parser(name, help=help_text.replace('%', '%%'), description=help_text))
    args = parser.parse_args(argv)
    try:
        return commands[args.command][1](args)
    except (BagError, ClipStoreError, ConfigError, CheckpointError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return 2
    except OSError as exc:   # an output path in a missing / read-only place, a file where a folder must be, ...
        print(f'error: {exc.strerror or exc}' + (f': {exc.filename}' if exc.filename else ''), file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())

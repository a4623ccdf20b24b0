"""The `predictor` executable (`ros2 run rodyn_ros predictor`): starts the inference process before anything
else, so it imports torch while this process imports rclpy and the node (about a second on a 2-core CPU),
then runs the node (`rodyn_ros.nodes.predictor.main`). Only multiprocessing is imported before the child
starts; `--help` starts none."""
from __future__ import annotations

import sys


def main(args: list[str] | None = None) -> int:
    argv = sys.argv if args is None else args
    early = None
    if not {'-h', '--help'} & set(argv[1:]):
        from ..serving.inference_process import EarlyChild
        early = EarlyChild()
    from .predictor import main as node_main
    return node_main(argv, early=early)


if __name__ == '__main__':
    raise SystemExit(main())

"""Ask a running predictor to score candidate plans and print the answer (docs/node.md, "Scoring candidate
plans").

    python examples/score_plans.py --k 8 --horizon 8 --timeout 30

Builds K plans that move the end effector from its current pose (read from --ee-pose-topic) in K directions,
publishes them on /rodyn/candidate_plans as Float32MultiArray [K, H, 8] with a request id in dim 0's label,
waits for the /rodyn/plan_scores answer carrying the same id, and prints one line per plan: its predicted
return and spread over samples. Exit 0 with an answer, 1 without one before --timeout.
"""
from __future__ import annotations

import argparse
import sys
import time
import uuid

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from std_msgs.msg import Float32MultiArray, MultiArrayDimension


def candidate_plans(pose: np.ndarray, gripper: float, k: int, horizon: int, step_m: float) -> np.ndarray:
    """(K, H, 8): K straight-line motions of `step_m` per frame in directions spread on the horizontal circle."""
    plans = np.zeros((k, horizon, 8), np.float32)
    for i in range(k):
        angle = 2 * np.pi * i / k
        direction = np.array([np.cos(angle), np.sin(angle), 0.0])
        for j in range(horizon):
            plans[i, j, :3] = pose[:3] + direction * step_m * (j + 1)
            plans[i, j, 3:7] = pose[3:7]
            plans[i, j, 7] = gripper
    return plans


def to_message(plans: np.ndarray, request_id: str) -> Float32MultiArray:
    k, h, a = plans.shape
    msg = Float32MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=request_id, size=k, stride=k * h * a),
                      MultiArrayDimension(label='frames', size=h, stride=h * a),
                      MultiArrayDimension(label='action', size=a, stride=a)]
    msg.data = plans.ravel().tolist()
    return msg


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--k', type=int, default=8, help='candidate plans')
    p.add_argument('--horizon', type=int, default=8, help='frames per plan (at most the node\'s horizon)')
    p.add_argument('--step', type=float, default=0.01, help='metres per frame of each straight-line plan')
    p.add_argument('--gripper', type=float, default=0.5, help='gripper value held by every plan')
    p.add_argument('--ee-pose-topic', default='/end_effector_pose')
    p.add_argument('--candidates-topic', default='/rodyn/candidate_plans')
    p.add_argument('--scores-topic', default='/rodyn/plan_scores')
    p.add_argument('--timeout', type=float, default=30.0, help='seconds to wait for the pose and the answer')
    args = p.parse_args(argv)

    rclpy.init()
    node = rclpy.create_node('score_plans_client')
    pose, answer = [], []
    node.create_subscription(PoseStamped, args.ee_pose_topic, lambda m: pose.append(m), qos_profile_sensor_data)
    request_id = f'client-{uuid.uuid4().hex[:8]}'
    node.create_subscription(Float32MultiArray, args.scores_topic,
                             lambda m: answer.append(m) if m.layout.dim and m.layout.dim[0].label == request_id
                             else None, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    pub = node.create_publisher(Float32MultiArray, args.candidates_topic, 10)
    end = time.monotonic() + args.timeout
    try:
        while not pose and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        if not pose:
            print(f'no EE pose on {args.ee_pose_topic} within {args.timeout:g} s', file=sys.stderr)
            return 1
        q = pose[-1].pose
        current = np.array([q.position.x, q.position.y, q.position.z, q.orientation.x, q.orientation.y,
                            q.orientation.z, q.orientation.w])
        plans = candidate_plans(current, args.gripper, args.k, args.horizon, args.step)
        msg = to_message(plans, request_id)
        last_sent = 0.0
        while not answer and time.monotonic() < end:
            if time.monotonic() - last_sent > 2.0:     # again while unanswered (e.g. the node was still loading)
                pub.publish(msg)
                last_sent = time.monotonic()
            rclpy.spin_once(node, timeout_sec=0.1)
        if not answer:
            print(f'no answer on {args.scores_topic} within {args.timeout:g} s', file=sys.stderr)
            return 1
        scores = np.asarray(answer[0].data, np.float32).reshape(args.k, 2)
        for i, (ret, spread) in enumerate(scores):
            print(f'plan {i}: heading {360 * i / args.k:5.1f} deg, predicted return {ret:8.4f} +- {spread:.4f}')
        print(f'best: plan {int(np.argmax(scores[:, 0]))} (request {request_id})')
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())

"""Imitation learning on real or imagined demonstrations: a small DP3-style point-cloud policy, its data
windows and normalizers, `rodyn train-policy`, `rodyn eval-policy` (closed loop in Meta-World) and the
experiment that compares real, imagined and null-world-model training data (docs/imitation_experiment.md).
"""

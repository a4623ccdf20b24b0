"""Metrics and evaluation commands: `rodyn eval-tokenizer` (reconstruction.py) and `rodyn evaluate`
(rollouts.py). Pure torch / numpy; LPIPS and FVD only with user-provided weights."""

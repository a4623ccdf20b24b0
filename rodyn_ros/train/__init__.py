"""Training entry points (`rodyn train-tokenizer`, later `rodyn train-ar`) and their shared engine."""

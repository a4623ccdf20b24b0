"""Training commands: `rodyn train-tokenizer` (reconstruction.py), `rodyn train-ar` (ar.py) and
`rodyn train-mask` (segmentation.py), all on the one loop in engine.py."""

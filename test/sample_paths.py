"""Paths of the small sample data shipped in the repository (see samples/README.md)."""
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE_DATASET = REPO / 'samples' / 'metaworld_64.zarr'
SAMPLE_BAG = REPO / 'samples' / 'metaworld_push_bag'

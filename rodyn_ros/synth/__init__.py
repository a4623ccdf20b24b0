"""Imagined demonstrations: `rodyn synthesize` (recorded actions imagined forward by the world model) and
`rodyn export-dp3` (any clip store into 3D Diffusion Policy's zarr layout)."""

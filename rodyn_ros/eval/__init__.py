"""Metrics and evaluation commands. Pure torch / numpy; LPIPS and FVD only with user-provided weights."""

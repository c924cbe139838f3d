"""Datasets: the typed sample, the on-disk format, the synthetic generator and the DAIR-V2X reader."""

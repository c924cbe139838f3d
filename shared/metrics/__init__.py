"""Vectorized HD-map evaluation: chamfer-distance AP under the MapTR protocol (``chamfer_ap``)
and the file-level ``v2i score`` command (``score``)."""

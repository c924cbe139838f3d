"""Procedural V2I intersections: layout -> traffic -> camera rigs -> rendering -> dataset files."""

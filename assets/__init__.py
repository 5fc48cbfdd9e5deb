"""Packaged data: rover URDF, DEM tiles with provenance, trained agents."""

"""Exports of a reconstruction: the articulation record, simulator files (URDF, MJCF)."""

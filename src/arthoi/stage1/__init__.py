"""Stage I: the object articulation from the video (SPEC §3.2)."""

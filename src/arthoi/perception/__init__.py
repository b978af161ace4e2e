"""Observations from the video (tracks, masks, human pose). MediaPipe loads lazily."""

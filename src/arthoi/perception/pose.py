"""MediaPipe Pose (0.10.21, its bundled "full" model) on video frames."""

from __future__ import annotations

import numpy as np


def pose_detection_rate(frames: np.ndarray, min_confidence: float = 0.5) -> tuple[float, np.ndarray]:
    """Run MediaPipe Pose on each frame [T, H, W, 3] uint8 RGB.

    Returns:
        (fraction of frames with a detected person, detected [T] bool).
    """
    import mediapipe as mp

    detected = np.zeros(len(frames), bool)
    with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1,
                                min_detection_confidence=min_confidence,
                                min_tracking_confidence=min_confidence) as pose:
        for t, frame in enumerate(frames):
            res = pose.process(np.ascontiguousarray(frame))
            detected[t] = res.pose_landmarks is not None
    return float(detected.mean()) if len(frames) else 0.0, detected

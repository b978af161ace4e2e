"""The procedural video prior: articulated objects, a room, a scripted human, rendered with
exact ground truth. It stands in for a video diffusion model when none is available."""

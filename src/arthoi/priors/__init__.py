"""Video priors: sources of the interaction video (procedural generator; later VDM backends)."""

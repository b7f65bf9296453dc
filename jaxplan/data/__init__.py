"""Data sources -> Scene, and Scene -> Sample -> Batch features."""

"""Evaluation: from simdrive's world model to EPDMS frames, protocols, the scene cache and the runner."""

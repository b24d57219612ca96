"""Stereo feature matching: the OpenCV matcher and the ``feature_matcher_node``."""

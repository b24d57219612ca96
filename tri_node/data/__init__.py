"""Data for tri_node: the paper's synthetic scenes, the simulator and the Middlebury pair."""

"""Data for tri_node: the paper's scenes, the demo's rig, the simulator, the Middlebury pair."""

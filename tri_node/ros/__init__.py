"""The ROS 2 glue of tri_node: the triangulation node, its parameters, QoS and diagnostics."""

"""Benchmarks of tri_node (``tri_node bench``) and the soak test: tooling, not the product."""

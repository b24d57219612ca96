"""The experiments of Hartley & Sturm (1997), reproduced (``tri_node experiments``)."""

"""Benchmarks of tri_node (``tri_node bench SUITE``) and the soak test: tooling, not the product.

:mod:`~tri_node.bench.cli` dispatches ``tri_node bench SUITE`` to the suite's module:
:mod:`~tri_node.bench.core`, :mod:`~tri_node.bench.fallback`, :mod:`~tri_node.bench.node`
(with :mod:`~tri_node.bench.harness`, :mod:`~tri_node.bench.relay`,
:mod:`~tri_node.bench.driver`, :mod:`~tri_node.bench.callbacks` and
:mod:`~tri_node.bench.node_report`), :mod:`~tri_node.bench.replay` and
:mod:`~tri_node.bench.frame`; :mod:`~tri_node.bench.common` holds what they share.
:mod:`~tri_node.bench.soak` is ``tri_node soak``.
"""

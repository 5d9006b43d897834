"""Benchmarks of the ROS graph: :mod:`t3dp_nodes.bench.graph` (``t3dp bench graph``: latency through the
nodes, a process each) and :mod:`t3dp_nodes.bench.soak` (``t3dp bench soak``: the graph on the twin for minutes:
memory, errors, latency over time). Production code (the nodes, ``t3dp up``) imports neither (an import-linter
contract in ``pyproject.toml``)."""

"""Benchmarks of the ROS graph: :mod:`t3dp_nodes.bench.graph` (``t3dp bench graph``: latency through the
nodes, a process each), :mod:`t3dp_nodes.bench.soak` (``t3dp bench soak``: the graph on the twin for minutes:
memory, errors, latency over time), :mod:`t3dp_nodes.bench.discovery` (a joining process's first message) and
:mod:`t3dp_nodes.bench.clouds` (CPU per camera cloud taken; their child processes: :mod:`.children`).
Production code (the nodes, ``t3dp up``) imports none of them (an import-linter contract in ``pyproject.toml``)."""

"""Every benchmark of the ROS-free core, one module per thing measured; ``t3dp bench ...`` prints their JSON.

* :mod:`t3dp_core.bench.preprocess` - a D435i cloud through the preprocessing (``t3dp bench preprocess``),
  and the timing helpers the other core benches share;
* :mod:`t3dp_core.bench.language` - one instruction through the text encoder (``t3dp bench language``);
* :mod:`t3dp_core.bench.policy` - one chunk, optimised against DP3's plain loop (``t3dp bench policy``);
* :mod:`t3dp_core.bench.training` - stage III throughput, optimised against the plain step (``t3dp bench train``).

Production code imports none of them (an import-linter contract in ``pyproject.toml``).
"""

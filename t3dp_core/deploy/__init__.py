"""Deployment logic without ROS: what the nodes adapt and the twin evaluator runs unchanged.

- :mod:`t3dp_core.deploy.planner`: observation history, replan gate, embedding check, inference, the chunk rows.
- :mod:`t3dp_core.deploy.bridge`: chunk execution with limits, max step, watchdog, enable and e-stop.
- :mod:`t3dp_core.deploy.loop`: the two composed for a synchronous caller (the twin evaluator).
- :mod:`t3dp_core.deploy.embedding`: the instruction embedding as the policy receives it.
"""

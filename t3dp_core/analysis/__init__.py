"""Representation analyses of the paper's appendix B: specification geometry and the same-state action probe."""

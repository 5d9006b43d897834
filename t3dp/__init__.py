"""t3dp command-line interface (``t3dp --help``). The library lives in t3dp_core, t3dp_nodes and t3dp_sim."""

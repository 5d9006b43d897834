"""T3DP models: behaviour encoder (stage I), text encoder + alignment losses (stage II), DP3 policy (stage III)."""

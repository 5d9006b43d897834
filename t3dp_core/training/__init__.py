"""Training loops of the three T3DP stages and what they share (seeding, splits, logs, resume)."""

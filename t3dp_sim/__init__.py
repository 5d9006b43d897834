"""MuJoCo digital twin of the PiPer + D435i cell."""

"""PiPer kinematics."""

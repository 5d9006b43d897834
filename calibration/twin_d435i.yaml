# Twin D435i mount (ground truth).
# Made by: python -m t3dp_core.calibration.defaults
parent_frame: base_link
child_frame: camera_depth_optical_frame
translation:
- 0.62
- 0.0
- 0.6
rotation_xyzw:
- -0.6837437725216611
- -0.6837437725216611
- 0.1802621799985979
- 0.1802621799985979
workspace:
  min:
  - 0.1
  - -0.28
  - 0.008
  max:
  - 0.48
  - 0.28
  - 0.32
provenance:
  date: '2026-12-13'
  method: ground_truth
  num_poses: 0
  residual_rms_m: 0.0
  notes: t3dp twin camera, exact

# `cellpose6d synth --cell` for table-top layouts: the generator drops parts into a bin, so the
# table top is a wide tray with a 2 cm rim on a larger table; the camera is the YCB-Video
# Kinect's calibration. Metres; poses 4x4 T_a_b.
name: ycbv-tabletop
camera:
  K: [[1066.778, 0.0, 312.9869], [0.0, 1067.487, 241.3109], [0.0, 0.0, 1.0]]
  width: 640
  height: 480
gripper:
  palm_size: [0.1, 0.03, 0.05]
  finger_size: [0.012, 0.022, 0.055]
  finger_tip_past_tcp: 0.01
  max_opening: 0.085
  min_opening: 0.0
  approach_dir_base: [0.0, 0.0, -1.0]
  max_approach_angle_deg: 60.0
bin:
  inner_size: [0.7, 0.5, 0.02]
  wall: 0.005
  floor: 0.005
  T_base_bin: [[1, 0, 0, 0.6], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
table:
  size: [1.6, 1.2, 0.05]
  centre_xy: [0.6, 0.0]
  height: 0.0

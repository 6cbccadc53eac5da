# `cellpose6d synth --cell` for the upright layout on a bare table (SynthConfig.tabletop(),
# docs/sensors.md): the default cell's camera, gripper and table, no bin. Metres; poses 4x4 T_a_b.
name: tabletop
camera:
  K: [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]]
  width: 640
  height: 480
T_base_cam: [[1.0, 0.0, 0.0, 0.6], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.8], [0.0, 0.0, 0.0, 1.0]]
gripper:
  palm_size: [0.1, 0.03, 0.05]
  finger_size: [0.012, 0.022, 0.055]
  finger_tip_past_tcp: 0.01
  max_opening: 0.085
  min_opening: 0.0
  approach_dir_base: [0.0, 0.0, -1.0]
  max_approach_angle_deg: 60.0
table:
  size: [1.2, 0.9, 0.05]
  centre_xy: [0.6, 0.0]
  height: 0.0

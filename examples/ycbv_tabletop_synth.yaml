# `cellpose6d synth --randomised --config` for renders of the YCB-Video meshes: table-top scenes
# of standing parts (layout upright: each part in one of its stable poses, drawn by its
# probability, at a random yaw, apart from the others within 0.6 x 0.45 m of the support's
# centre; docs/sensors.md), on the tray of examples/ycbv_tabletop_cell.yaml. The dataset's
# Kinect calibration (fx 1066.8, fy 1067.5 px at 640x480; principal point within 8 px of the
# centre); cameras 0.6-1.3 m from the layout, 35-65 deg from vertical with a level horizon (the
# table plane fitted to the 40 local test frames lies 54-55 deg from the optical axis, 0.63-1.28 m
# along it); 3-9 parts; the mixed depth-sensor model with structured light drawn half the time.
# Looks, lights and sensor strength stay randomised (SynthConfig.randomised()).
# examples/ycbv_tabletop_pile.yaml: the same with the parts dropped in a pile.
camera: {fx_range: [1062.0, 1072.0], aspect_jitter: 0.001, pp_jitter_px: 8.0, distance_m: [0.6, 1.3], min_tilt_deg: 35.0, max_tilt_deg: 65.0, level_roll: true, roll_deg: [-15.0, 15.0], target_jitter_m: 0.12}
min_parts: 3
max_parts: 9
layout: upright
upright: {area_m: [0.6, 0.45]}
sensor: mixed
kinect: {weight: 2.0}

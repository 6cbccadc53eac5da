# The pile layout for renders of the YCB-Video meshes (the renders of docs/real_sensor.md,
# "Learned segmentation on the real frames"); examples/ycbv_tabletop_synth.yaml stands the parts
# upright instead, seen from table-top viewpoints.
#
# `cellpose6d synth --randomised --config` for renders of the YCB-Video meshes
# (docs/real_sensor.md): the dataset's Kinect
# calibration (fx 1066.8, fy 1067.5 px at 640x480; principal point within 8 px of the centre),
# table-top viewing distances (the real parts lie 0.53-1.10 m from the camera) and oblique
# views, 3-9 parts per layout, the mixed depth-sensor model with structured light drawn half
# the time. Looks, lights and sensor strength stay randomised (SynthConfig.randomised()).
camera: {fx_range: [1062.0, 1072.0], aspect_jitter: 0.001, pp_jitter_px: 8.0, distance_m: [0.7, 1.2], max_tilt_deg: 55.0, target_jitter_m: 0.12}
min_parts: 3
max_parts: 9
sensor: mixed
kinect: {weight: 2.0}
layout: pile

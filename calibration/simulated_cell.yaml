# Example of a calibrated cell: the output of docs/calibration.md's workflow on simulated views
# (cellpose6d calibrate simulate sim --views 15 --size 1280x960 --seed 0); truth: cellpose6d.calibrate.simulate.default_camera and default_handeye(eye_in_hand=False).
# Grasp cell. Units: metres; T_* are 4x4 row-major poses T_a_b (maps frame-b points to frame a).
# camera.dist: OpenCV order (k1, k2, p1, p2, k3[, k4, k5, k6]). Written by cellpose6d calibrate.
name: cell
camera:
  K:
  - [1108.1101467962267, 0.0, 641.8638248242568]
  - [0.0, 1109.264984583035, 478.38195853865034]
  - [0.0, 0.0, 1.0]
  width: 1280
  height: 960
  dist: [-0.11812994120031849, 0.07940908170825613, 0.0006241323520973365, -0.0004907157423146923, -0.014054231459263294]
T_base_cam:
- [0.9992325932057813, -0.014352095503559058, 0.03644505494448669, 0.6002365135956914]
- [-0.02046796262450124, -0.9846332985241755, 0.17343105241969786, 0.02009710905528319]
- [0.03339591563727448, -0.17404391627419408, -0.984171442395424, 0.7999690158657098]
- [0.0, 0.0, 0.0, 1.0]
gripper:
  palm_size: [0.1, 0.03, 0.05]
  finger_size: [0.012, 0.022, 0.055]
  finger_tip_past_tcp: 0.01
  max_opening: 0.085
  min_opening: 0.0
  approach_dir_base: [0.0, 0.0, -1.0]
  max_approach_angle_deg: 60.0
bin:
  inner_size: [0.4, 0.3, 0.15]
  wall: 0.01
  floor: 0.01
  T_base_bin:
  - [1.0, 0.0, 0.0, 0.6]
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, 1.0, 0.0]
  - [0.0, 0.0, 0.0, 1.0]
table:
  size: [1.2, 0.9, 0.05]
  centre_xy: [0.6, 0.0]
  height: 0.0
calibration:
  date: '2026-12-17T06:05:58Z'
  rms_px: 0.0659
  residuals:
    intrinsics:
      rms_px: 0.0659
      views_used: 15
      views_rejected: []
      board_not_found: []
      coverage: 0.917
      tilt_range_deg: 24.6
      per_view_rms_px: {img_00.png: 0.0444, img_01.png: 0.0591, img_02.png: 0.0815, img_03.png: 0.0928, img_04.png: 0.0729,
        img_05.png: 0.031, img_06.png: 0.0589, img_07.png: 0.0868, img_08.png: 0.0845, img_09.png: 0.0443, img_10.png: 0.0377,
        img_11.png: 0.0743, img_12.png: 0.0563, img_13.png: 0.0312, img_14.png: 0.0745}
      std_px: {fx: 0.4395, fy: 0.4266, cx: 0.5032, cy: 0.4503}
      fx: 1108.1101467962267
      fy: 1109.264984583035
      cx: 641.8638248242568
      cy: 478.38195853865034
    handeye:
      setup: eye-to-hand
      method: ml-refined
      rotation_deg: 0.03665
      translation_mm: 0.1688
      reprojection_px: 0.3478
      views_used: 15
      views_rejected: []
      methods:
        tsai: {rotation_deg: 0.03666, translation_mm: 0.1754, reprojection_px: 0.3569}
        park: {rotation_deg: 0.03651, translation_mm: 0.1762, reprojection_px: 0.3541}
        horaud: {rotation_deg: 0.03651, translation_mm: 0.1765, reprojection_px: 0.3542}
        andreff: {rotation_deg: 0.03653, translation_mm: 0.1924, reprojection_px: 0.3788}
        daniilidis: {rotation_deg: 0.03668, translation_mm: 0.1807, reprojection_px: 0.3745}
        robot-world-shah: {rotation_deg: 0.03651, translation_mm: 0.2146, reprojection_px: 0.4026}
        robot-world-li: {rotation_deg: 0.03652, translation_mm: 0.2438, reprojection_px: 0.5027}
        ml-refined: {rotation_deg: 0.03665, translation_mm: 0.1688, reprojection_px: 0.3478}
      board_not_found: []
  command: {intrinsics: 'cellpose6d calibrate intrinsics --board charuco:8x6:30:22:DICT_5X5_100 --model 5 --cell calibration/simulated_cell.yaml
      sim/img_00.png sim/img_01.png sim/img_02.png sim/img_03.png sim/img_04.png sim/img_05.png sim/img_06.png sim/img_07.png
      sim/img_08.png sim/img_09.png sim/img_10.png sim/img_11.png sim/img_12.png sim/img_13.png sim/img_14.png', handeye: 'cellpose6d
      calibrate handeye --eye-to-hand --robot-poses sim/robot_poses.csv --units mm --rotation quat --board charuco:8x6:30:22:DICT_5X5_100
      --cell calibration/simulated_cell.yaml --robot-repeatability 0.1 0.02 sim/img_00.png sim/img_01.png sim/img_02.png sim/img_03.png
      sim/img_04.png sim/img_05.png sim/img_06.png sim/img_07.png sim/img_08.png sim/img_09.png sim/img_10.png sim/img_11.png
      sim/img_12.png sim/img_13.png sim/img_14.png'}

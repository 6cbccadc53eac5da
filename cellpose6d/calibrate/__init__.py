"""Cell calibration: camera intrinsics and distortion, hand-eye, depth-to-colour registration,
merged into the cell YAML; a simulated data set generator with known truth.

One module per concern: ``boards`` (spec parsing, detection), ``intrinsics``, ``handeye``,
``robot_poses``, ``registration``, ``undistort`` (the frames' distortion model, applied by the
Pipeline), ``simulate``, ``cellfile``; ``cli`` is ``cellpose6d calibrate``.
"""

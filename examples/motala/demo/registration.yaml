# RegistrationServiceConfig (`skyfuse serve all --registration-config`).
# The camera's cloud against the LiDAR map: point-to-point inlier RMSE 1.1 m although its shift is right to 0.15 m
# (measured: (+1.47, -2.14, +0.33) m for a bias of (-1.5, +2.0, +0.3) ENU). The RMSE is the spacing of two sparse
# clouds (1.3 m camera, 100 k target subsample) plus tree crowns seen differently, not a misfit: gate at 1.5 m.
max_inlier_rmse_m: 1.5

# RegistrationServiceConfig (`skyfuse serve all --registration-config`): the defaults, measured to be the right ones.
# The camera's cloud against the LiDAR map: a right shift had point-to-point inlier RMSE 1.12 m (two sparse clouds,
# 1.07 m camera spacing, 100 k target subsample, tree crowns seen differently) and was rejected at 1.0 m; but a
# 1.5 m gate admitted partial fits (corrections of (0.4, -1.0) m for a (1.5, -2.0) m bias, in 3 of 3 runs), so the
# gate stays at 1.0 m and the camera registers on a later, larger overlap. Caveat (measured, unresolved): RMSE does
# not tell the camera's right fits from wrong ones: right shifts (0.06-0.4 m off) came with 1.07-1.20 m, a 5 m wrong
# one with 1.14 m, so in 2 of the last 3 runs fw0 ended unregistered with a right shift rejected.
max_inlier_rmse_m: 1.0
max_source_points: 30000
min_constraint: 120  # 30 let fw0 register on open ground to a 6.9 m wrong shift
# The camera's first registrations on a small overlap were wrong under the 1.0 m gate too (59 k overlap points:
# 2.2 m off); those on 190 k and 292 k were within 0.3 m: wait for 150 k points of the camera over the map.
min_overlap_points: 150000
